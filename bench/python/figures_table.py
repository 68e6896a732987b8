"""The README's table of measured figures, from the raw output of bench/figures.sh.

Every number comes from a JSON file that run wrote; nothing is typed in.
"""
import argparse
import glob
import json
import os


def load(path):
    with open(path) as f:
        return json.load(f)


def deg(v):
    return f"{v:.4f}°"


def rms(d):
    return f"{deg(d['rms_deg']['tilt_x'])} / {deg(d['rms_deg']['tilt_y'])}"


def run_row(what, cmd, d):
    f = d["frames"]
    dropped = sum(f.get("dropped", {}).values()) if isinstance(f.get("dropped"), dict) else f.get("dropped", 0)
    cpu = d["cpu_ms_per_frame"]
    e2e = d["e2e_us"]
    return (
        f"| {what} | `{cmd}` | {f['captured']} captured, {f['measured']} measured, {dropped} dropped; "
        f"RMS {rms(d)}, valid but wrong {d['valid_but_wrong']}; capture → PLC ack p50 {e2e['p50'] / 1000:.2f} ms, "
        f"p99 {e2e['p99'] / 1000:.2f} ms, p99.99 {e2e['p9999'] / 1000:.2f} ms; CPU per keyframe median "
        f"{cpu['keyframe_median']:.2f} ms, per tracked frame {cpu['tracked_median']:.2f} ms |"
    )


def eval_row(what, cmd, d):
    return (
        f"| {what} | `{cmd}` | {d['valid']} of {d['images']} valid, valid but wrong {d['valid_but_wrong']}; "
        f"RMS {rms(d)}, max {deg(d['max_abs_deg']['tilt_x'])} / {deg(d['max_abs_deg']['tilt_y'])}; "
        f"CPU per image median {d['time_ms']['median']:.1f} ms |"
    )


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--dir", required=True)
    ap.add_argument("--date", required=True)
    ap.add_argument("--machine", required=True)
    a = ap.parse_args()
    rows = ["| what | command | measured |", "|---|---|---|"]
    rows.append(run_row("demo, 30 fps, 30 s, tracking on", "tiltcam demo --seconds 30", load(f"{a.dir}/demo.json")))
    acc = load(f"{a.dir}/accept.json")
    with open(f"{a.dir}/accept.rc") as f:
        verdict = "ACCEPTED" if f.read().strip() == "0" else "NOT ACCEPTED"
    seconds = round(acc["seconds"])
    rows.append(
        run_row(
            f"acceptance run, 60 fps, {seconds} s",
            f"tiltcam run --config rt-config/demo60.toml --seconds {seconds} --report R",
            acc,
        )
    )
    with open(f"{a.dir}/accept.txt") as f:
        failed = [line.strip() for line in f if "FAIL" in line]
    rows.append(
        f"| its acceptance (e2e p99 ≤ 6 ms, p99.99 ≤ 15 ms, 0 dropped, CPU medians ≤ 5 / 1.5 ms) | "
        f"`tiltcam accept --report R …` | **{verdict}**{': ' + '; '.join(failed) if failed else ''} |"
    )
    rows.append(
        eval_row(
            "tiltcam's renderer, 200 images, tilts in ±10°, each a keyframe",
            "tiltcam synth --kind continuous --count 200 --out D && tiltcam eval --dataset D",
            load(f"{a.dir}/eval-continuous.json"),
        )
    )
    for path in sorted(glob.glob(f"{a.dir}/eval-holdout-*.json")):
        name = os.path.basename(path)[len("eval-holdout-") : -len(".json")]
        rows.append(
            eval_row(
                f"independent renderer: holdout-sample/{name}",
                f"tiltcam eval --dataset …/holdout-sample/{name}",
                load(path),
            )
        )
    print(f"Measured on {a.date}, {a.machine}, by `bash bench/figures.sh`:\n")
    print("\n".join(rows))


if __name__ == "__main__":
    main()
