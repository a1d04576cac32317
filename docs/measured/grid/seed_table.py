"""Print the per-arm table docs/grid.md shows (and, once an arm has two seeds, the report's per-seed
table), from a grid report's results.json (no number by hand).

python docs/measured/grid/seed_table.py docs/measured/grid/cpu-table1/results.json
"""

import json
import sys

from robot_dift.grid.report import format_diff, per_seed_table  # the report's own formatting

r = json.load(open(sys.argv[1]))
tasks = list(dict.fromkeys(c["task"] for c in r["cells"]))
pooled = {(row["arm"], row["task"]): row for row in r["arm_task"]}  # pooled over each arm's complete seeds


def diff(a, key):
    d = (a.get("vs_reference") or {}).get(key)
    return "reference" if not d else format_diff(d)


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

# each seed's average, and its difference from the reference on that seed (once an arm has two seeds)
rows = per_seed_table(r, min_seeds=2)
if rows:
    print()
    print("\n".join(rows[3:]))  # the table without the report's heading
