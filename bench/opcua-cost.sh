#!/usr/bin/env bash
# What the OPC UA server costs the real-time pipeline: `tiltcam demo` run in
# turn without the server, with it and nobody connected, and with one asyncua
# client subscribed to FrameSeq, TiltX and TiltY at sampling interval 0 (every
# frame), side by side:
#
#   bash bench/opcua-cost.sh [--seconds S] [--rounds N] [--out DIR]
#
# Each round runs the three cases once, S s each (default 30, 2 rounds), so
# drift of the machine shows in every case alike. Prints the table (e2e p99,
# every stage's service p99, the server's own publish latency, frames) and
# writes it with the raw JSON to DIR (default /tmp/tiltcam-opcua-cost).
# asyncua comes from tests/peers/setup-peers.sh; TILTCAM_BIN=PATH runs that
# binary instead of building one.
set -euo pipefail
here="$(cd "$(dirname "$0")/.." && pwd)"
cd "$here"
seconds=30
rounds=2
out=/tmp/tiltcam-opcua-cost
while [ $# -gt 0 ]; do
    case "$1" in
        --seconds) seconds="$2"; shift 2 ;;
        --rounds) rounds="$2"; shift 2 ;;
        --out) out="$2"; shift 2 ;;
        -h|--help) sed -n '2,15p' "$0"; exit 0 ;;
        *) echo "opcua-cost.sh: unknown option $1 (see --help)" >&2; exit 2 ;;
    esac
done
python="${TILTCAM_PEER_PYTHON:-$here/.venv-peers/bin/python}"
[ -x "$python" ] || { echo "opcua-cost.sh: no $python: run bash tests/peers/setup-peers.sh" >&2; exit 2; }
# TILTCAM_BIN: a binary built already (no cargo build here).
if [ -z "${TILTCAM_BIN:-}" ]; then cargo build --release --quiet --bin tiltcam; fi
bin="${TILTCAM_BIN:-${CARGO_TARGET_DIR:-$here/target}/release/tiltcam}"
rm -rf "$out" && mkdir -p "$out"
port=18484

run_case() { # name round
    local name="$1" round="$2" args=()
    [ "$name" != "no-opcua" ] && args=(--opcua "opc.tcp://127.0.0.1:$port" --opcua-pki "$out/pki")
    "$bin" demo --every 0 --seconds "$seconds" --json "$out/$name-$round.json" --control "$out/ctl.sock" "${args[@]}" \
        >"$out/$name-$round.txt" 2>&1 &
    local pid=$!
    if [ "$name" = "subscribed" ]; then
        for _ in $(seq 100); do grep -q "OPC UA server on" "$out/$name-$round.txt" && break; sleep 0.1; done
        # Subscribed for all but the first and last 3 s of the run.
        sleep 2
        "$python" bench/python/opcua_subscriber.py "opc.tcp://127.0.0.1:$port" "$((seconds - 6))" \
            >"$out/subscriber-$round.txt" 2>&1 || echo "opcua-cost.sh: the subscriber failed (see $out/subscriber-$round.txt)" >&2
    fi
    wait "$pid" || true
}

for r in $(seq "$rounds"); do
    for c in no-opcua idle subscribed; do
        echo "opcua-cost: round $r, $c, $seconds s" >&2
        run_case "$c" "$r"
    done
done

python3 - "$out" "$rounds" <<'PY' | tee "$out/table.md"
import json, statistics, sys
out, rounds = sys.argv[1], int(sys.argv[2])
cases = ["no-opcua", "idle", "subscribed"]
runs = {c: [json.load(open(f"{out}/{c}-{r}.json")) for r in range(1, rounds + 1)] for c in cases}
def median(c, f):
    vals = [f(s) for s in runs[c]]
    vals = [v for v in vals if v is not None]
    return statistics.median(vals) if vals else None
rows = [("e2e p99 (µs)", lambda s: s["e2e_us"]["p99"]),
        ("capture→pose p99 (µs)", lambda s: s["pipeline_us"]["p99"])]
for st in sorted(runs["no-opcua"][0]["stages"]):
    rows.append((f"{st} service p99 (µs)", lambda s, st=st: s["stages"][st]["p99_us"]))
rows += [("OPC UA publish p50 (µs)", lambda s: (s.get("opcua") or {}).get("publish_us", {}).get("p50")),
         ("OPC UA publish p99 (µs)", lambda s: (s.get("opcua") or {}).get("publish_us", {}).get("p99")),
         ("frames captured", lambda s: s["frames"]["captured"]),
         ("frames dropped", lambda s: sum(s["frames"]["dropped"].values()))]
print(f"median of {rounds} rounds per case\n")
print("| figure | " + " | ".join(cases) + " | subscribed vs no-opcua |")
print("|---|" + "---|" * (len(cases) + 1))
for name, f in rows:
    vals = [median(c, f) for c in cases]
    rel = f"{100 * (vals[2] - vals[0]) / vals[0]:+.1f} %" if vals[0] and vals[2] is not None else "–"
    print(f"| {name} | " + " | ".join("–" if v is None else f"{v:g}" for v in vals) + f" | {rel} |")
PY
