"""N headless Chromium browsers (Debian's chromium-headless-shell, driven by
Playwright) watching tiltcam's page for S seconds: the live image (MJPEG)
and the live state (server-sent events) as a plant engineer's browser
would. Used by bench/web-cost.sh.

    web_watchers.py URL N SECONDS

Prints one JSON line per browser at the end: frames of the live image it
decoded, status events it received.
"""

import json
import sys
import time

from playwright.sync_api import sync_playwright

COUNT_FRAMES = """
window.__events = 0;
const es = new EventSource('/events');
es.onmessage = () => { window.__events += 1; };
"""


def main():
    url, n, seconds = sys.argv[1], int(sys.argv[2]), float(sys.argv[3])
    with sync_playwright() as p:
        browsers = [
            p.chromium.launch(executable_path="/usr/bin/chromium-headless-shell", args=["--no-sandbox"])
            for _ in range(n)
        ]
        pages = []
        for b in browsers:
            page = b.new_page(viewport={"width": 1280, "height": 900})
            page.add_init_script(COUNT_FRAMES)
            page.goto(url)
            pages.append(page)
        for page in pages:
            page.wait_for_function("document.getElementById('live').naturalWidth > 0", timeout=60_000)
        print(json.dumps({"watching": n}), flush=True)
        time.sleep(seconds)
        for i, page in enumerate(pages):
            print(json.dumps({"browser": i, "events": page.evaluate("window.__events")}), flush=True)
        for b in browsers:
            b.close()


if __name__ == "__main__":
    main()
