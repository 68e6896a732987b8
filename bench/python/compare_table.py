#!/usr/bin/env python3
"""The side-by-side table of bench/compare.sh, from the JSON it left in DIR.

    /usr/bin/python3 bench/python/compare_table.py DIR [--bench]

CPU time is compared with CPU time: the Python chains' process time per
frame (one OpenCV thread) against the appliance's stage-thread CPU per frame
(`tiltcam run --json`, cpu_ms_per_frame) and the tracking bench's thread CPU.
`tiltcam eval` reports wall time only; its row is wall time, and so is its ratio.
"""

import json
import os
import sys


def main():
    out = sys.argv[1]
    bench = "--bench" in sys.argv[2:]

    def load(name):
        with open(os.path.join(out, name)) as f:
            return json.load(f)

    study, tk, ts, ev = (load(n) for n in ("study.json", "tuned_keyframes.json", "tuned_sequence.json", "tiltcam_eval.json"))
    run, runk = load("tiltcam_run.json"), load("tiltcam_run_keyframes.json")

    def rms(r):
        return "%.3f / %.3f" % (r["tilt_x"], r["tilt_y"]) if r else "-"

    def cpu(d):
        return "%.2f / %.2f / %.2f" % (d["mean"], d["p50"], d["p99"]) if d and d.get("count") else "-"

    def kind(r, k):
        return r.get("frame_kinds", {}).get(k, {})

    bench_row = None
    if bench:
        for line in open(os.path.join(out, "tracking_bench.txt")):
            if "(default)" in line:
                f = line.split()
                # ... rms_x rms_y max_x max_y trk_rmsx trk_rmsy invalid keys cpu_key cpu_trk cpu_all
                bench_row = {"rms_x": float(f[-11]), "rms_y": float(f[-10]), "key": float(f[-3]), "trk": float(f[-2]), "keys": int(f[-4]), "invalid": int(f[-5])}
        if bench_row is None:
            raise SystemExit("tracking_bench.txt: no '(default)' row (did the bench's configuration names change?)")

    widths = (44, 18, 22, 22, 15, 8)

    def row(*cells):
        print("  ".join(str(c).ljust(n) for c, n in zip(cells, widths)).rstrip())

    head = ("chain", "frames", "keyframe CPU ms", "tracked CPU ms", "RMS x / y deg", "valid")
    print()
    print("CPU per frame in ms, mean / p50 / p99 (one core, one OpenCV thread); the appliance gives")
    print("the mean of its stage threads' CPU per frame. RMS over valid frames.")
    print()
    print("continuous: %d images, tilts uniform in +-10 deg, each measured on its own" % study["images"])
    row(*head)
    row("study chain, OpenCV-Python", "every image", cpu(study["cpu_ms"]), "-", rms(study["rms_deg"]), "%d/%d" % (study["valid"], study["images"]))
    row("tuned chain, OpenCV-Python", "every image", cpu(tk["keyframe"]["cpu_ms"]), "-", rms(tk["rms_deg"]), "%d/%d" % (tk["valid"], tk["images"]))
    kc = runk["cpu_ms_per_frame"]["keyframe"]
    row("tiltcam run, tracking off", "every image", "%.2f (mean)" % kc, "-", rms(runk["rms_deg"]), "%d/%d" % (runk["valid_with_truth"], runk["frames"]["captured"]))
    row("tiltcam eval (wall time: - / p50 / p99)", "every image", "- / %.2f / %.2f" % (ev["time_ms"]["median"], ev["time_ms"]["p99"]), "-", rms(ev["rms_deg"]), "%d/%d" % (ev["valid"], ev["images"]))
    print()
    print("steps: classes21 x 30 in order (30-frame holds, 1 deg steps), tracked between keyframes")
    row(*head)
    row("tuned chain, OpenCV-Python", "%d key + %d trk" % (ts["keyframe"]["frames"], ts["tracked"]["frames"]), cpu(ts["keyframe"]["cpu_ms"]), cpu(ts["tracked"]["cpu_ms"]), rms(ts["rms_deg"]), "%d/%d" % (ts["valid"], ts["images"]))
    rc = run["cpu_ms_per_frame"]
    row("tiltcam run, tracking on", "%d key + %d trk" % (kind(run, "keyframe").get("captured", 0), kind(run, "tracked").get("captured", 0)), "%.2f (mean)" % rc["keyframe"], "%.2f (mean)" % rc["tracked"], rms(run["rms_deg"]), "%d/%d" % (run["valid_with_truth"], run["frames"]["captured"]))
    if bench_row:
        print()
        print("demo profile: cargo bench --bench tracking, its own 600 rendered frames, one thread")
        row(*head)
        row("tiltcam Chain::measure_next", "%d key + %d trk" % (bench_row["keys"], 600 - bench_row["keys"]), "%.2f (mean)" % bench_row["key"], "%.2f (mean)" % bench_row["trk"], "%.3f / %.3f" % (bench_row["rms_x"], bench_row["rms_y"]), "%d inv." % bench_row["invalid"])
    print()
    print("Ratios, CPU mean to CPU mean (> 1: tiltcam takes less):")

    def ratio(name, a, b):
        print("  %-56s %5.2f   (%.2f ms vs %.2f ms)" % (name, a / b, a, b))

    ratio("keyframe: study chain / tiltcam run (continuous)", study["cpu_ms"]["mean"], kc)
    ratio("keyframe: tuned chain / tiltcam run (continuous)", tk["keyframe"]["cpu_ms"]["mean"], kc)
    ratio("keyframe: tuned chain / tiltcam run (steps)", ts["keyframe"]["cpu_ms"]["mean"], rc["keyframe"])
    ratio("tracked:  tuned chain / tiltcam run (steps)", ts["tracked"]["cpu_ms"]["mean"], rc["tracked"])
    if bench_row:
        ratio("keyframe: tuned chain (continuous) / tiltcam bench", tk["keyframe"]["cpu_ms"]["mean"], bench_row["key"])
        ratio("tracked:  tuned chain (steps) / tiltcam bench", ts["tracked"]["cpu_ms"]["mean"], bench_row["trk"])
    e = ev["time_ms"]["median"]
    print("Wall, median to median: study / tiltcam eval %.2f (%.2f vs %.2f ms), tuned / tiltcam eval %.2f (%.2f vs %.2f ms)"
          % (study["wall_ms"]["p50"] / e, study["wall_ms"]["p50"], e, tk["keyframe"]["wall_ms"]["p50"] / e, tk["keyframe"]["wall_ms"]["p50"], e))
    with open(os.path.join(out, "compare.json"), "w") as f:
        json.dump({
            "study": study, "tuned_keyframes": tk, "tuned_sequence": ts, "tiltcam_eval": ev,
            "tiltcam_run_steps": {"cpu_ms_per_frame": rc, "rms_deg": run["rms_deg"], "frame_kinds": run.get("frame_kinds")},
            "tiltcam_run_continuous": {"cpu_ms_per_frame": runk["cpu_ms_per_frame"], "rms_deg": runk["rms_deg"]},
            "bench_tracking_default": bench_row,
        }, f, indent=1)
    with open("/proc/loadavg") as f:
        load_avg = f.read().split()[:3]
    print("\nraw results: %s/*.json; load average at the end: %s (other work on the machine inflates every row)" % (out, " ".join(load_avg)))


if __name__ == "__main__":
    main()
