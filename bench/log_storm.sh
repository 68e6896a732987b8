#!/usr/bin/env bash
# Real-time latency during a log storm, side by side with a quiet run (issue
# 17 item 5): `tiltcam run` on the demo cell for SECONDS, in turns quiet
# (TILTCAM_LOG=warn, the default) and storming (TILTCAM_LOG=trace: every
# library's trace lines too, the PLC writer's Modbus exchanges among them;
# the line counts are printed), ROUNDS times each, stderr through a pipe to a
# file. Prints per run the log lines written and the p99 of the real-time
# paths from the run's summary (capture -> pose, capture -> PLC ack, and each
# stage's service time), then the storm's p99 against the quiet one's
# (medians over the rounds). The logging is non-blocking (a logger thread),
# so the storm should cost the stages nothing but the queueing of a line.
#
#   bash bench/log_storm.sh [SECONDS] [ROUNDS] [OUT-DIR]   (30, 2, /var/tmp/tiltcam-log-storm)
#
# TILTCAM: the binary (default target/release/tiltcam under CARGO_TARGET_DIR).
set -euo pipefail
here="$(cd "$(dirname "$0")/.." && pwd)"
seconds="${1:-30}"
rounds="${2:-2}"
out="${3:-/var/tmp/tiltcam-log-storm}"
bin="${TILTCAM:-${CARGO_TARGET_DIR:-$here/target}/release/tiltcam}"
[ -x "$bin" ] || { echo "log_storm: no binary at $bin (cargo build --release, or set TILTCAM)" >&2; exit 2; }
rm -rf "$out"
mkdir -p "$out"

for r in $(seq 1 "$rounds"); do
    for mode in quiet storm; do
        level=warn
        [ "$mode" = storm ] && level=trace
        dir="$out/$mode-$r"
        mkdir -p "$dir/runtime"
        # stderr through a pipe, as under systemd (the journal reads a pipe).
        RUNTIME_DIRECTORY="$dir/runtime" TILTCAM_LOG="$level" "$bin" run --config "$here/rt-config/demo.toml" \
            --seconds "$seconds" --json "$dir/summary.json" --control "$dir/runtime/control.sock" \
            2> >(cat >"$dir/stderr.log") >"$dir/stdout.log"
        wait
        echo "log_storm: $mode round $r: $(wc -l <"$dir/stderr.log") log lines"
    done
done

python3 - "$out" "$rounds" <<'EOF'
import json, statistics, sys
out, rounds = sys.argv[1], int(sys.argv[2])
def figures(mode, r):
    s = json.load(open(f"{out}/{mode}-{r}/summary.json"))
    f = {"pipeline_us (capture->pose)": s["pipeline_us"]["p99"]}
    if s.get("e2e_us"):
        f["e2e_us (capture->PLC ack)"] = s["e2e_us"]["p99"]
    for name, st in sorted(s.get("stages", {}).items()):
        if st.get("count"):
            f[f"{name} service_us"] = st["p99_us"]
    return f, s.get("best_effort")
runs = {m: [figures(m, r) for r in range(1, rounds + 1)] for m in ["quiet", "storm"]}
for m, rs in runs.items():
    for r, (f, be) in enumerate(rs, 1):
        print(f"{m} round {r} (best_effort {be}): " + ", ".join(f"{k} p99 {v}" for k, v in f.items()))
print(f"p99, median over {rounds} rounds: quiet -> storm")
worst = None
for k in runs["quiet"][0][0]:
    q = statistics.median(f[k] for f, _ in runs["quiet"] if k in f)
    s = statistics.median(f[k] for f, _ in runs["storm"] if k in f)
    rise = (s - q) / q * 100 if q else 0.0
    print(f"  {k:<30} {q:>8.0f} -> {s:>8.0f} us  ({rise:+.1f} %)")
    if k.startswith(("pipeline", "e2e")):
        worst = rise if worst is None else max(worst, rise)
print(f"worst rise of the end-to-end p99s: {worst:+.1f} % (issue 17 asks <= 5 %)")
EOF
