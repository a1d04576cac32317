#!/usr/bin/env bash
# Snapshot the 2026-12-21 grid run into docs/measured/grid/run-2026-12-21/<spec>/ while it runs (or after):
# rebuild each spec's report from the records in runs/grid (with the latency column), save every finished
# cell to the archive (docs/measured/grid/cells), and copy the spec and its jobs' timings beside the report.
#   bash docs/measured/grid/snapshot.sh              # both specs
# A fresh checkout rebuilds the same reports from the committed archive alone:
#   robot-dift grid --spec docs/measured/grid/run-2026-12-21/cpu-table1.toml \
#       --spec docs/measured/grid/run-2026-12-21/cpu-table2.toml --out runs/grid --archive docs/measured/grid/cells --report
# (the run's specs as they stood: the shipped cpu-table1 / cpu-table2 moved to another regime on 2026-12-25)
set -euo pipefail
cd "$(dirname "$0")/../../.."
out=docs/measured/grid/run-2026-12-21
# The running grid rewrites runs/grid/reports/<spec>/ (without the latency column) after every cell, so
# the report is written straight into $out/<spec>/ (--report-to), never copied from there.
.venv/bin/robot-dift grid --spec "$out/cpu-table1.toml" --spec "$out/cpu-table2.toml" --out runs/grid --report --report-to "$out" \
    --archive docs/measured/grid/cells \
    --latency docs/measured/latency_paper_cpu.json --latency docs/measured/latency_paper_cpu_grid_rows.json \
    > /dev/null
for spec in cpu-table1 cpu-table2; do
    cp "$out/$spec.toml" "$out/$spec/spec.toml"
    .venv/bin/python - "$spec" "$out/$spec/timings.json" <<'PY'
import json, sys
from robot_dift.grid.plan import GridPlan
from robot_dift.grid.spec import load_spec
plan = GridPlan(load_spec(sys.argv[1]), "runs/grid")
timings = json.load(open("runs/grid/timings.json"))
json.dump({k: v for k, v in timings.items() if k in plan.jobs}, open(sys.argv[2], "w"), indent=2)
PY
done
echo "snapshot at $(date -u '+%H:%M UTC'): $(ls -d docs/measured/grid/cells/eval/*/*/* 2>/dev/null | wc -l) cells archived"
