"""tiltcam's web page in a real browser: Playwright (PyPI) drives Debian's
chromium-headless-shell (no browser download). Run by tests/web_browser.rs
against a running `tiltcam demo --web ... --inject-faults camera_stall`.

    web_page.py URL TOKEN SCREENSHOT_DIR

Prints one JSON object per step on stdout; the Rust test holds them
against the demo's own output. Exits non-zero when a step cannot complete.
"""

import json
import sys
import time

from playwright.sync_api import sync_playwright

HEADLESS_SHELL = "/usr/bin/chromium-headless-shell"
# Generous: a loaded CI machine.
WAIT_MS = 90_000

# Notes every alarm the page shows, as it shows it (an alarm may come and go
# while the test looks at something else).
WATCH_ALARMS = """
window.__alarms = [];
new MutationObserver(() => {
  const a = document.getElementById('alarm');
  if (a && !a.classList.contains('hidden')) {
    const text = a.innerText;
    if (!window.__alarms.includes(text)) window.__alarms.push(text);
  }
}).observe(document, { subtree: true, childList: true, attributes: true, characterData: true });
"""


def step(name, **fields):
    print(json.dumps({"step": name, **fields}), flush=True)


def answer_after_click(page, button):
    before = page.inner_text("#answer")
    page.click(button)
    page.wait_for_function(
        "before => { const t = document.getElementById('answer').innerText; return t && t !== before; }",
        arg=before,
        timeout=WAIT_MS,
    )
    return page.inner_text("#answer")


def main():
    url, token, shots = sys.argv[1], sys.argv[2], sys.argv[3]
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=HEADLESS_SHELL, args=["--no-sandbox"])
        page = browser.new_page(viewport={"width": 1280, "height": 900})
        page.add_init_script(WATCH_ALARMS)
        page.on("dialog", lambda d: d.accept())
        page.goto(url)

        page.wait_for_function("document.getElementById('live').naturalWidth > 0", timeout=WAIT_MS)
        step("image", natural_width=page.evaluate("document.getElementById('live').naturalWidth"))

        # The injected camera stall: the alarm and what to do about it.
        page.wait_for_function("window.__alarms.length > 0", timeout=WAIT_MS)
        if page.is_visible("#alarm"):
            page.screenshot(path=f"{shots}/alarm.jpg", type="jpeg", quality=80)
        step("alarm", texts=page.evaluate("window.__alarms"))

        # Measurements again: the readouts, with the frame they belong to.
        page.wait_for_selector("#alarm.hidden", state="attached", timeout=WAIT_MS)
        page.wait_for_function(
            "document.getElementById('validity').innerText.startsWith('valid')", timeout=WAIT_MS
        )
        readouts = []
        for _ in range(8):
            r = page.evaluate(
                """() => ({ seq: Number(document.getElementById('validity').dataset.seq),
                           valid: document.getElementById('validity').innerText.startsWith('valid'),
                           x: document.getElementById('tx').innerText,
                           y: document.getElementById('ty').innerText,
                           x_class: document.getElementById('rx').className })"""
            )
            readouts.append(r)
            time.sleep(0.3)
        step("readouts", readouts=readouts)
        # The texture check: the bound the reference's texture allows, beside the achieved σ.
        page.wait_for_function(
            "document.getElementById('texture').innerText.includes('bound, refined points')", timeout=WAIT_MS
        )
        step("texture", text=page.inner_text("#texture"))
        # The live image's points by what became of them: the legend's counts over a few seconds, most seen.
        legend, colours = {}, {}
        for _ in range(10):
            for name, n, colour in page.evaluate(
                """() => [...document.querySelectorAll('#points-legend .reason')]
                          .map((s) => [s.dataset.reason, s.innerText.split(': ').pop(), s.style.color])"""
            ):
                legend[name] = max(legend.get(name, 0), int(n) if n.isdigit() else 0)
                colours[name] = colour
            time.sleep(0.3)
        step("points", legend=legend, colours=colours)
        # The calibration's coverage map: drawn on its canvas, the pixels read back.
        page.wait_for_function("document.getElementById('coverage').dataset.reached !== undefined", timeout=WAIT_MS)
        step("coverage", verdict=page.inner_text("#coverage-verdict"), drawn=page.evaluate(
            """(() => { const c = document.getElementById('coverage');
                        const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
                        let green = 0, dark_red = 0;
                        for (let i = 0; i < d.length; i += 4) {
                          if (d[i + 1] > 120 && d[i + 1] > d[i] + 40) green++;
                          if (d[i] === 0x4a && d[i + 1] === 0x1f) dark_red++;
                        }
                        return { reached: Number(c.dataset.reached), cells: Number(c.dataset.cells),
                                 green_px: green, empty_px: dark_red }; })()"""))
        page.screenshot(path=f"{shots}/page.jpg", type="jpeg", quality=80, full_page=True)

        # Run mode, no token: refused.
        step("re-reference without token", answer=answer_after_click(page, "#reref"))
        # Edit mode with the token, confirmed: done, and the epoch moves on.
        page.fill("#token", token)
        step("edit mode", answer=answer_after_click(page, "#edit"))
        page.wait_for_function("document.getElementById('mode').innerText === 'edit'", timeout=WAIT_MS)
        step("re-reference with token", answer=answer_after_click(page, "#reref"))
        page.wait_for_function(
            "document.getElementById('epoch').innerText === 'reference epoch 2'", timeout=WAIT_MS
        )
        step("epoch", text=page.inner_text("#epoch"), log=page.inner_text("#log"))
        page.screenshot(path=f"{shots}/edit.jpg", type="jpeg", quality=80, full_page=True)
        browser.close()


if __name__ == "__main__":
    main()
