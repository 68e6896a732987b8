"""The side-by-side table of a bench that runs the 60-fps cell in several
cases, in turn, round after round (bench/web-cost.sh, bench/cross-check-cost.sh):
the median over the rounds of each case's figures, from the runs' --json
summaries OUT/CASE-ROUND.json, and the last case against the first.

    python3 bench/python/side_by_side.py OUT ROUNDS NOTE CASE...
"""
import json
import statistics
import sys

out, rounds, note, cases = sys.argv[1], int(sys.argv[2]), sys.argv[3], sys.argv[4:]
runs = {c: [json.load(open(f"{out}/{c}-{r}.json")) for r in range(1, rounds + 1)] for c in cases}


def med(c, f):
    return statistics.median(f(s) for s in runs[c])


rows = [("e2e p99 (µs)", lambda s: s["e2e_us"]["p99"]),
        ("e2e p99.9 (µs)", lambda s: s["e2e_us"]["p999"]),
        ("CPU per keyframe, median (ms)", lambda s: s["cpu_ms_per_frame"]["keyframe_median"]),
        ("CPU per tracked frame, median (ms)", lambda s: s["cpu_ms_per_frame"]["tracked_median"])]
for st in sorted(runs[cases[0]][0]["stages"]):
    rows.append((f"{st} service p99 (µs)", lambda s, st=st: s["stages"][st]["p99_us"]))
rows += [("frames captured", lambda s: s["frames"]["captured"]),
         ("frames dropped", lambda s: sum(s["frames"]["dropped"].values()))]
print(f"median of {rounds} rounds per case; {note}\n")
print("| figure | " + " | ".join(cases) + f" | {cases[-1]} vs {cases[0]} |")
print("|---|" + "---|" * (len(cases) + 1))
for name, f in rows:
    vals = [med(c, f) for c in cases]
    rel = f"{100 * (vals[-1] - vals[0]) / vals[0]:+.1f} %" if vals[0] else "–"
    print(f"| {name} | " + " | ".join(f"{v:g}" for v in vals) + f" | {rel} |")
