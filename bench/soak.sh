#!/usr/bin/env bash
# The soak (issue 17 item 8): `tiltcam run` on the demo cell for SECONDS
# (default 3600) with a fault every 30 s (--inject-faults recoverable), niced, while
# this script samples the process every 10 s: RSS (VmRSS), open file
# descriptors, and the /dev/shm files it has mapped (count and bytes: its own
# only, whatever else runs on the machine). At the end it checks the run's
# summary and fault report and says PASSED or FAILED:
#   - RSS, fds and shm bytes flat within 2 %: the median of the last tenth
#     of the samples against the median of the first tenth after every fault
#     kind has occurred once (and at least 60 s in): start-up and each kind's
#     first occurrence allocate once (cpu_hog's threads' stacks, which the C
#     library keeps for reuse; plc_away's new simulator), which is not a
#     leak. A fault's passing excursion (plc_away stops the built-in PLC
#     simulator and its sockets for 5 s) is not growth; the min and max are
#     printed beside it;
#   - accounting exact (captured = measured + dropped), valid_but_wrong 0;
#   - every fault passed (visible within 2 frame periods, no valid frame
#     during it) and the fault report's own verdict.
#
#   bash bench/soak.sh [SECONDS] [OUT-DIR]      (OUT-DIR default /var/tmp/tiltcam-soak)
#
# TILTCAM: the binary (default target/release/tiltcam under CARGO_TARGET_DIR).
# FAULT_EVERY: seconds between faults (default 30; a short soak with 10 runs
# every fault kind several times in 10 minutes).
set -euo pipefail
here="$(cd "$(dirname "$0")/.." && pwd)"
seconds="${1:-3600}"
fault_every="${FAULT_EVERY:-30}"
out="${2:-/var/tmp/tiltcam-soak}"
bin="${TILTCAM:-${CARGO_TARGET_DIR:-$here/target}/release/tiltcam}"
[ -x "$bin" ] || { echo "soak: no binary at $bin (cargo build --release, or set TILTCAM)" >&2; exit 2; }
rm -rf "$out"
mkdir -p "$out/report" "$out/runtime"
samples="$out/samples.csv"
echo "t_s,rss_kb,fds,shm_files,shm_bytes" >"$samples"

RUNTIME_DIRECTORY="$out/runtime" nice -n 10 "$bin" run --config "$here/rt-config/demo.toml" \
    --seconds "$seconds" --inject-faults recoverable --fault-every "$fault_every" --fault-duration 3 \
    --report "$out/report" --json "$out/summary.json" --control "$out/runtime/control.sock" \
    >"$out/stdout.log" 2>"$out/stderr.log" &
pid=$!
trap 'kill $pid 2>/dev/null || true' INT TERM
t0=$(date +%s)
while kill -0 "$pid" 2>/dev/null; do
    t=$(( $(date +%s) - t0 ))
    rss=$(awk '/^VmRSS:/ {print $2}' "/proc/$pid/status" 2>/dev/null || true)
    fds=$(ls "/proc/$pid/fd" 2>/dev/null | wc -l)
    shm=$(awk '$6 ~ /^\/dev\/shm\// {print $6}' "/proc/$pid/maps" 2>/dev/null | sort -u || true)
    nshm=$(printf '%s\n' "$shm" | grep -c . || true)
    bytes=0
    for f in $shm; do
        [ -e "$f" ] && bytes=$(( bytes + $(stat -c %s "$f") ))
    done
    [ -n "$rss" ] && echo "$t,$rss,$fds,$nshm,$bytes" >>"$samples"
    sleep 10
done
set +e
wait "$pid"
code=$?
set -e
echo "soak: tiltcam run ended with exit code $code after $(( $(date +%s) - t0 )) s; samples in $samples"

python3 - "$samples" "$out/summary.json" "$out/report/faults.json" "$code" <<'EOF'
import csv, json, statistics, sys
samples, summary, faults, code = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
rows = [r for r in csv.DictReader(open(samples))]
fr = json.load(open(faults))
# When every kind of the plan had occurred once and was over (campaign time,
# which starts a little after the process; one more sample period of margin).
firsts = {}
for r in fr["faults"]:
    firsts.setdefault(r["fault"], r["injected_s"] + r["lasted_s"])
settled = max(firsts.values()) + 10 if len(firsts) == len(fr["plan"]["faults"]) else 0
since = max(60, settled)
late = [r for r in rows if int(r["t_s"]) >= since]
ok = True
def flat(name):
    global ok
    v = [int(r[name]) for r in late]
    if not v:
        print(f"{name}: no samples after {since:.0f} s"); ok = False; return
    lo, hi = min(v), max(v)
    tenth = max(1, len(v) // 10)
    early, late_ = statistics.median(v[:tenth]), statistics.median(v[-tenth:])
    growth = (late_ - early) / early * 100 if early else (0.0 if late_ == 0 else float("inf"))
    good = abs(growth) <= 2.0
    ok &= good
    print(f"{name}: median of the first tenth {early:g}, of the last tenth {late_:g}: {growth:+.2f} % "
          f"({'flat' if good else 'NOT flat'} within 2 %); min {lo}, max {hi}, first {v[0]}, last {v[-1]}")
for n in ["rss_kb", "fds", "shm_files", "shm_bytes"]:
    flat(n)
print(f"samples: {len(rows)} ({len(late)} from {since:.0f} s on" + (", when every fault kind had occurred once)" if settled else ")"))
s = json.load(open(summary))
f = s["frames"]
dropped = sum(f["dropped"].values())
balanced = f["captured"] == f["measured"] + dropped
print(f"accounting: captured {f['captured']} = measured {f['measured']} + dropped {dropped} ({'exact' if balanced else 'NOT exact'}); dropped by reason {f['dropped']}")
vbw = s.get("valid_but_wrong")
print(f"valid_but_wrong: {vbw}")
worst = fr.get("worst_visible_periods")
# A skipped fault (one the configuration cannot have, e.g. wrong_reference
# without [classifier] model) was not injected: said apart, not a failure.
skipped = {}
for r in fr["faults"]:
    if r["skipped"] is not None:
        skipped.setdefault((r["fault"], r["skipped"]), 0)
        skipped[(r["fault"], r["skipped"])] += 1
failed = [r for r in fr["faults"] if not r["ok"] and r["skipped"] is None]
print(f"faults: {fr['passed']} of {fr['injected']} passed; worst visible after {worst} frame periods; alarm codes seen {fr['alarm_codes_seen']}, status bits {fr['status_bits_seen']}")
for (kind, why), n in skipped.items():
    print(f"  skipped {n} times: {kind}: {why}")
for r in failed[:10]:
    print(f"  failed: {r['fault']} at {r['injected_s']:.1f} s: visible after {r['visible_after_periods']} periods, valid during {r['valid_measurements_of_faulty_frames']}, problem {r.get('problem')}")
ok &= balanced and vbw == 0 and not failed and fr["passed"] == fr["injected"] and code == 0
ok &= worst is not None and worst <= 2.0
print("soak PASSED" if ok else "soak FAILED")
sys.exit(0 if ok else 1)
EOF
