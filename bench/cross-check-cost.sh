#!/usr/bin/env bash
# What the classifier's cross-check (`[classifier] model`) costs the
# real-time pipeline, in the 60-fps acceptance run: rt-config/demo60.toml
# without it and with it, in turn, round after round, each run followed by
# `tiltcam accept` with the acceptance budget (bench/figures.sh's):
#
#   bash bench/cross-check-cost.sh --model DIR [--seconds S] [--rounds N] [--out DIR]
#
# DIR is a model from `tiltcam classify train` for the demo's rendered cell
# (docs/classifier.md). Each run lasts S s (default 60; 2 rounds). Prints the
# side-by-side table (e2e p99, every stage's service p99, CPU per frame,
# frames), each run's verdict and what the cross-check compared, and writes
# them with the raw JSON to OUT (default /tmp/tiltcam-cross-check-cost).
# Set TILTCAM to a built binary to skip the build.
set -euo pipefail
here="$(cd "$(dirname "$0")/.." && pwd)"
cd "$here"
seconds=60
rounds=2
out=/tmp/tiltcam-cross-check-cost
model=
while [ $# -gt 0 ]; do
    case "$1" in
        --model) model="$(realpath "$2")"; shift 2 ;;
        --seconds) seconds="$2"; shift 2 ;;
        --rounds) rounds="$2"; shift 2 ;;
        --out) out="$2"; shift 2 ;;
        -h|--help) sed -n '2,14p' "$0"; exit 0 ;;
        *) echo "cross-check-cost.sh: unknown option $1 (see --help)" >&2; exit 2 ;;
    esac
done
[ -n "$model" ] && [ -d "$model" ] || { echo "cross-check-cost.sh: --model DIR (a trained model) is needed" >&2; exit 2; }
bin="${TILTCAM:-}"
if [ -z "$bin" ]; then
    cargo build --release --quiet --bin tiltcam
    bin="${CARGO_TARGET_DIR:-$here/target}/release/tiltcam"
fi
rm -rf "$out" && mkdir -p "$out"
cp rt-config/demo60.toml "$out/off.toml"
{ cat rt-config/demo60.toml; printf '\n[classifier]\nmodel = "%s"\nrate_hz = 1\n' "$model"; } >"$out/on.toml"

for r in $(seq "$rounds"); do
    for c in off on; do
        echo "cross-check-cost: round $r, cross-check $c, $seconds s" >&2
        "$bin" run --config "$out/$c.toml" --seconds "$seconds" --report "$out/$c-$r" --json "$out/$c-$r.json" \
            >"$out/$c-$r.txt" 2>&1 || true
        "$bin" accept --report "$out/$c-$r" --max-e2e-p99-us 6000 --max-e2e-p9999-us 15000 --max-dropped 0 \
            --max-keyframe-cpu-p50-us 5000 --max-tracked-cpu-p50-us 1500 >"$out/accept-$c-$r.txt" 2>&1 || true
    done
done

{
    python3 bench/python/side_by_side.py "$out" "$rounds" "the 60-fps cell, each run $seconds s" off on
    echo
    for r in $(seq "$rounds"); do
        for c in off on; do
            python3 - "$out/$c-$r.json" "$out/accept-$c-$r.txt" "$c $r" <<'PY'
import json, sys
s = json.load(open(sys.argv[1]))
verdict = open(sys.argv[2]).read().strip().splitlines()
cc = s.get("cross_check")
said = "" if not cc else f"; cross-check: {cc.get('classified')} classified, {cc.get('compared')} compared, {cc.get('disagreed')} disagreed"
print(f"- {sys.argv[3]}: valid_but_wrong {s['valid_but_wrong']}; accept: {verdict[-1] if verdict else '?'}{said}")
PY
        done
    done
} | tee "$out/table.md"
