"""Print the per-arm table docs/grid.md shows (and, once two seeds are in, the per-seed table), from a
grid report's results.json (no number by hand).

python docs/measured/grid/seed_table.py docs/measured/grid/cpu-table1/results.json
"""

import json
import sys

r = json.load(open(sys.argv[1]))
tasks = list(dict.fromkeys(c["task"] for c in r["cells"]))
pooled = {(row["arm"], row["task"]): row for row in r["arm_task"]}  # the report pools the seeds present


def diff(a, key):
    d = (a.get("vs_reference") or {}).get(key)
    return "reference" if not d else f"{d['diff']:+.2f} [{d['ci95'][0]:+.2f}, {d['ci95'][1]:+.2f}]"


def rate(arm, t):
    row = pooled.get((arm, t))
    return "-" if row is None else f"{row['successes']}/{row['episodes']} = {row['rate']:.2f}"


print(
    "| arm | "
    + " | ".join(tasks)
    + " | average | contact avg | average - reference [95%] | contact - reference [95%] |"
)
print("|---|" + "---|" * (len(tasks) + 4))
for arm, a in r["arms"].items():
    if a.get("average") is None:
        continue
    row = [rate(arm, t) for t in tasks]
    avg, con = a["average"], a["contact_sensitive_average"]
    print(
        f"| {arm} | " + " | ".join(row) + f" | {avg:.2f} | {con:.2f} | {diff(a, 'average')} | "
        f"{diff(a, 'contact_sensitive_average')} |"
    )

# each seed's average, and its difference from the reference on that seed (once the report has them)
seeds = [str(s) for s in r["seeds"]]
if any(len(a.get("seed_averages") or {}) > 1 for a in r["arms"].values()):
    print()
    print("| arm | " + " | ".join(f"seed {s}" for s in seeds) + " | std across seeds |")
    print("|---|" + "---|" * (len(seeds) + 1))
    for arm, a in r["arms"].items():
        per = a.get("seed_averages") or {}
        d = ((a.get("vs_reference") or {}).get("average") or {}).get("per_seed", {})
        cols = [
            "-" if s not in per else f"{per[s]:.2f}" + (f" ({d[s]:+.2f})" if s in d else "") for s in seeds
        ]
        std = a.get("seed_average_std")
        print(f"| {arm} | " + " | ".join(cols) + f" | {'-' if std is None else f'{std:.2f}'} |")
