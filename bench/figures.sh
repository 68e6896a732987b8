#!/usr/bin/env bash
# The README's table of measured figures, measured again on this machine:
#
#   bash bench/figures.sh [--out DIR] [--acceptance-seconds N] [--no-readme]
#
# 1. builds tiltcam (release);
# 2. runs the 30-s demo (tracking on), the 60-fps acceptance run
#    (rt-config/demo60.toml, N s, default 60) and `tiltcam accept` on its
#    report with the plant's budgets, `tiltcam eval` on a rendered set of
#    200 images (tiltcam's own renderer) and on every set of
#    ../shared/data/holdout-sample (an independent renderer);
# 3. writes the table, with the machine and the date, between the
#    `figures:begin` / `figures:end` markers of README.md (unless
#    --no-readme), and a dated copy with the raw JSON's location to
#    docs/measurements/DATE-figures.md.
# Raw JSON and reports stay in DIR (default /tmp/tiltcam-figures).
set -euo pipefail
here="$(cd "$(dirname "$0")/.." && pwd)"
cd "$here"
out=/tmp/tiltcam-figures
accept_s=60
readme=1
while [ $# -gt 0 ]; do
    case "$1" in
        --out) out="$2"; shift 2 ;;
        --acceptance-seconds) accept_s="$2"; shift 2 ;;
        --no-readme) readme=0; shift ;;
        -h|--help) sed -n '2,17p' "$0"; exit 0 ;;
        *) echo "figures.sh: unknown option $1 (see --help)" >&2; exit 2 ;;
    esac
done
holdout="${TILTCAM_HOLDOUT:-$here/../shared/data/holdout-sample}"
[ -d "$holdout" ] || { echo "figures.sh: no holdout sample at $holdout (set TILTCAM_HOLDOUT)" >&2; exit 2; }

cargo build --release --quiet --bin tiltcam
bin="${CARGO_TARGET_DIR:-$here/target}/release/tiltcam"
rm -rf "$out" && mkdir -p "$out"

echo "figures: demo, 30 s" >&2
"$bin" demo --seconds 30 --every 0 --json "$out/demo.json" >"$out/demo.txt" 2>&1

echo "figures: acceptance run, rt-config/demo60.toml, $accept_s s" >&2
"$bin" run --config rt-config/demo60.toml --seconds "$accept_s" --report "$out/accept" --json "$out/accept.json" \
    >"$out/accept-run.txt" 2>&1
set +e
"$bin" accept --report "$out/accept" --max-e2e-p99-us 6000 --max-e2e-p9999-us 15000 --max-dropped 0 \
    --max-keyframe-cpu-p50-us 5000 --max-tracked-cpu-p50-us 1500 >"$out/accept.txt" 2>&1
echo $? >"$out/accept.rc"
set -e

echo "figures: eval, 200 rendered images" >&2
"$bin" synth --out "$out/continuous" --kind continuous --count 200 --force >/dev/null 2>&1
"$bin" eval --dataset "$out/continuous" --json >"$out/eval-continuous.json" 2>/dev/null

for set in "$holdout"/*/; do
    name="$(basename "$set")"
    echo "figures: eval, holdout $name" >&2
    "$bin" eval --dataset "$set" --json >"$out/eval-holdout-$name.json" 2>/dev/null
done

date="$(date -u +%Y-%m-%d)"
machine="$(nproc) logical CPUs, $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | sed 's/^ *//'), $(uname -r)"
table="$(python3 bench/python/figures_table.py --dir "$out" --date "$date" --machine "$machine")"
mkdir -p docs/measurements
{
    echo "# Measured figures, $date"
    echo
    echo "Made by \`bash bench/figures.sh --acceptance-seconds $accept_s\` on $machine."
    echo
    echo "$table"
} >"docs/measurements/$date-figures.md"
if [ "$readme" = 1 ]; then
    python3 - "$table" <<'EOF'
import re, sys
table = sys.argv[1]
text = open("README.md").read()
new, n = re.subn(r"(<!-- figures:begin -->\n).*?(<!-- figures:end -->)", lambda m: m.group(1) + table + "\n" + m.group(2), text, flags=re.S)
if n != 1:
    sys.exit("figures.sh: README.md needs one <!-- figures:begin --> ... <!-- figures:end --> block")
open("README.md", "w").write(new)
EOF
fi
echo "$table"
where="docs/measurements/$date-figures.md"
[ "$readme" = 1 ] && where="$where and README.md"
echo "figures: written to $where; raw output in $out" >&2
