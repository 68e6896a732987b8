#!/usr/bin/env bash
# What the web page costs the real-time pipeline: the 60-fps acceptance cell
# (rt-config/demo60.toml) run in turn without a web server, with the web
# server and nobody watching, and with three headless Chromium browsers
# watching the page (live image and live state), side by side:
#
#   bash bench/web-cost.sh [--seconds S] [--rounds N] [--browser-nice N] [--out DIR]
#
# Each round runs the three cases once, S s each (default 60, 2 rounds), so
# drift of the machine shows up in every case alike. Prints the table (e2e
# p99, every stage's service p99, CPU per frame by kind, frames) and writes
# it with the raw JSON to DIR (default /tmp/tiltcam-web-cost). Playwright
# and chromium-headless-shell come from tests/peers/setup-peers.sh.
#
# The browsers run on this machine, at `nice` N (default 19): in a plant
# they run on the engineers' own machines. The real-time stages preempt
# them at any nice; the synthetic camera's render thread (SCHED_OTHER) does
# not, and at nice 0 three browsers on 2 cores starve it of frames.
set -euo pipefail
here="$(cd "$(dirname "$0")/.." && pwd)"
cd "$here"
seconds=60
rounds=2
out=/tmp/tiltcam-web-cost
browser_nice=19
while [ $# -gt 0 ]; do
    case "$1" in
        --seconds) seconds="$2"; shift 2 ;;
        --rounds) rounds="$2"; shift 2 ;;
        --browser-nice) browser_nice="$2"; shift 2 ;;
        --out) out="$2"; shift 2 ;;
        -h|--help) sed -n '2,19p' "$0"; exit 0 ;;
        *) echo "web-cost.sh: unknown option $1 (see --help)" >&2; exit 2 ;;
    esac
done
python="${TILTCAM_PEER_PYTHON:-$here/.venv-peers/bin/python}"
[ -x "$python" ] || { echo "web-cost.sh: no $python: run bash tests/peers/setup-peers.sh" >&2; exit 2; }
cargo build --release --quiet --bin tiltcam
bin="${CARGO_TARGET_DIR:-$here/target}/release/tiltcam"
rm -rf "$out" && mkdir -p "$out"
port=18480

run_case() { # name round
    local name="$1" round="$2" json="$out/$1-$2.json" args=()
    [ "$name" != "no-web" ] && args=(--web "127.0.0.1:$port")
    "$bin" run --config rt-config/demo60.toml --seconds "$seconds" --json "$json" "${args[@]}" \
        >"$out/$name-$round.txt" 2>&1 &
    local pid=$!
    if [ "$name" = "3-browsers" ]; then
        for _ in $(seq 100); do curl -sf "http://127.0.0.1:$port/metrics" >/dev/null 2>&1 && break; sleep 0.1; done
        # Watch for all but the first and last 3 s of the run.
        nice -n "$browser_nice" "$python" bench/python/web_watchers.py "http://127.0.0.1:$port/" 3 "$((seconds - 8))" \
            >"$out/watchers-$round.txt" 2>&1 || echo "web-cost.sh: the watchers failed (see $out/watchers-$round.txt)" >&2
    fi
    wait "$pid" || true
}

for r in $(seq "$rounds"); do
    for c in no-web web-idle 3-browsers; do
        echo "web-cost: round $r, $c, $seconds s" >&2
        run_case "$c" "$r"
    done
done

python3 bench/python/side_by_side.py "$out" "$rounds" "browsers at nice $browser_nice" no-web web-idle 3-browsers \
    | tee "$out/table.md"
