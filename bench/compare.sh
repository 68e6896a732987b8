#!/usr/bin/env bash
# tiltcam side by side with the study's chain and a tuned chain in
# OpenCV-Python (issue 7 Targets), on the same rendered frames, one run:
#
#   bash bench/compare.sh [--out DIR] [--core N] [--no-bench]
#
# 1. installs Debian's python3-opencv (OpenCV 4.6, the very library tiltcam
#    links) for /usr/bin/python3 when it is missing — /usr/bin/python3, not
#    whatever `python3` is first on PATH (pyenv's does not see apt modules);
# 2. builds tiltcam, renders two sets: `continuous` (200 images, tilts
#    uniform in ±10°, every image measured on its own: keyframes) and
#    `steps` (classes21 × 30 in order: 30-frame holds and 1° steps, the
#    sequence for tracked frames);
# 3. runs, each pinned to one core with one OpenCV thread:
#    bench/python/study_chain.py and bench/python/tuned_chain.py on
#    `continuous`, tuned_chain.py --sequence on `steps`, `tiltcam eval --json`
#    on `continuous`; then the appliance (`tiltcam run`, threads pinned as
#    rt-config/demo.toml says) replaying `steps` at 30 fps with tracking on,
#    and `continuous` with tracking off (its CPU per keyframe on the frames
#    the Python chains measured); and `cargo bench --bench tracking` (single
#    thread, its own demo-profile frames) unless --no-bench;
# 4. prints one table (bench/python/compare_table.py): CPU per keyframe and
#    per tracked frame, RMS, and the ratio of each chain's CPU to tiltcam's.
#    Raw JSON stays in DIR.
set -euo pipefail
here="$(cd "$(dirname "$0")/.." && pwd)"
cd "$here"
out=/tmp/tiltcam-compare
core=1
bench=1
while [ $# -gt 0 ]; do
    case "$1" in
        --out) out="$2"; shift 2 ;;
        --core) core="$2"; shift 2 ;;
        --no-bench) bench=0; shift ;;
        -h|--help) sed -n '2,24p' "$0"; exit 0 ;;
        *) echo "compare.sh: unknown option $1 (see --help)" >&2; exit 2 ;;
    esac
done
py=/usr/bin/python3
sudo=""
[ "$(id -u)" -eq 0 ] || sudo=sudo
if ! "$py" -c 'import cv2, numpy' 2>/dev/null; then
    echo "== installing python3-opencv (Debian) for $py"
    $sudo apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq python3-opencv python3-numpy >/dev/null
fi
command -v taskset >/dev/null || { echo "compare.sh: taskset (util-linux) is needed" >&2; exit 1; }

echo "== building tiltcam (release)"
cargo build --release --quiet
bin="${CARGO_TARGET_DIR:-$here/target}/release/tiltcam"
mkdir -p "$out"
echo "== rendering the sets into $out"
"$bin" synth --out "$out/continuous" --kind continuous --count 200 --force >/dev/null 2>&1
"$bin" synth --out "$out/steps" --kind classes21 --count 30 --force >/dev/null 2>&1

# One core, one OpenCV thread for every single-threaded chain: tiltcam eval
# does not set OpenCV's thread count itself, OPENCV_FOR_THREADS_NUM does.
pin=(taskset -c "$core")
export OPENCV_FOR_THREADS_NUM=1
echo "== study chain (Python), continuous"
"${pin[@]}" "$py" bench/python/study_chain.py --dataset "$out/continuous" > "$out/study.json"
echo "== tuned chain (Python), continuous (keyframes)"
"${pin[@]}" "$py" bench/python/tuned_chain.py --profile fast --dataset "$out/continuous" > "$out/tuned_keyframes.json"
echo "== tuned chain (Python), steps (sequence, tracked)"
"${pin[@]}" "$py" bench/python/tuned_chain.py --profile fast --dataset "$out/steps" --sequence > "$out/tuned_sequence.json"
echo "== tiltcam eval, continuous"
"${pin[@]}" "$bin" eval --dataset "$out/continuous" --json > "$out/tiltcam_eval.json"
unset OPENCV_FOR_THREADS_NUM

# The appliance replaying the steps set: demo.toml with the source swapped.
frames=$(($(wc -l < "$out/steps/truth.csv") - 1))
"$py" - "$here/rt-config/demo.toml" "$out/steps" "$out/replay.toml" <<'EOF'
import re, sys
src, data, dst = sys.argv[1:]
text = open(src).read()
source = '[source]\nkind = "replay"\ndir = "%s"\nfps = 30\nloop = false\n\n' % data
assert "[source]" not in text and "[tracking]" not in text, "rt-config/demo.toml sets [source] or [tracking] now: update this script"
# the source swapped, and [tracking] for the keyframes-only run below to switch off
text = source + "[tracking]\nenabled = true\n\n" + text
open(dst, "w").write(text)
EOF
echo "== tiltcam run (appliance, tracking on), steps: $frames frames at 30 fps"
"$bin" run --config "$out/replay.toml" --seconds $((frames / 30 + 3)) --json "$out/tiltcam_run.json" > "$out/tiltcam_run.txt" 2>&1
# The same appliance on the continuous set with tracking off: every frame a
# keyframe, and its CPU per keyframe on the frames the Python chains measured
# (eval reports wall time only).
"$py" - "$out/replay.toml" "$out/continuous" "$out/replay_keyframes.toml" <<'EOF'
import re, sys
src, data, dst = sys.argv[1:]
text = open(src).read()
text, n = re.subn(r'^dir = ".*"$', 'dir = "%s"' % data, text, count=1, flags=re.M)
text, m = re.subn(r"^enabled = true", "enabled = false", text, count=1, flags=re.M)
assert n == 1 and m == 1, "replay.toml: no source dir or [tracking] enabled = true to change"
open(dst, "w").write(text)
EOF
kframes=$(($(wc -l < "$out/continuous/truth.csv") - 1))
echo "== tiltcam run (appliance, tracking off), continuous: $kframes frames at 30 fps"
"$bin" run --config "$out/replay_keyframes.toml" --seconds $((kframes / 30 + 3)) --json "$out/tiltcam_run_keyframes.json" > "$out/tiltcam_run_keyframes.txt" 2>&1

if [ "$bench" = 1 ]; then
    echo "== cargo bench --bench tracking -- --frames 600 (single thread, demo profile)"
    "${pin[@]}" cargo bench --quiet --bench tracking -- --frames 600 > "$out/tracking_bench.txt" 2>&1
fi

args=("$out")
[ "$bench" = 1 ] && args+=(--bench)
"$py" bench/python/compare_table.py "${args[@]}"
