"""Print the per-arm table docs/grid.md shows (and, once an arm has two seeds, the report's per-seed
table), from a grid report's results.json (no number by hand). Each difference is printed with its
headline interval (the seed-level t interval, Holm-corrected over the spec's comparisons; ** when
marked) and, in the next column, the layout-crossed bootstrap 95% interval. Reports written before
2026-12-22 have only the latter (their `ci95`), printed as before.

python docs/measured/grid/seed_table.py docs/measured/grid/cpu-table1/results.json
"""

import json
import sys

from robot_dift.grid.report import _ci, _signed, format_diff, per_seed_table  # the report's own formatting

r = json.load(open(sys.argv[1]))
tasks = list(dict.fromkeys(c["task"] for c in r["cells"]))
pooled = {(row["arm"], row["task"]): row for row in r["arm_task"]}  # pooled over each arm's complete seeds


def diff(a, key):
    d = (a.get("vs_reference") or {}).get(key)
    if not d:
        return "reference | -" if new else "reference"
    if "ci95" in d:  # a report from before the seed-level statistics
        return f"{_signed(d['diff'])} [{_signed(d['ci95'][0])}, {_signed(d['ci95'][1])}]"
    mark = "**" if d.get("marked") else ""
    return f"{mark}{format_diff(d)}{mark} | {_ci(d['layout_crossed_bootstrap']['ci'])}"


def rate(arm, t):
    row = pooled.get((arm, t))
    return "-" if row is None else f"{row['successes']}/{row['episodes']} = {row['rate']:.2f}"


new = any(
    "layout_crossed_bootstrap" in (a.get("vs_reference") or {}).get("average", {}) for a in r["arms"].values()
)
diffs = (
    " | average - reference [Holm t] | layout-crossed 95% | contact - reference [Holm t] | layout-crossed 95% |"
    if new
    else " | average - reference [95%] | contact - reference [95%] |"
)
print("| arm | " + " | ".join(tasks) + " | average | contact avg" + diffs)
print("|---|" + "---|" * (len(tasks) + (6 if new else 4)))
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
