"""Does a recomputed root make the same cells? Re-make an archived cell in this root and compare its
episodes with the archived ones record for record (outcome, steps; not timing). Appends the result to
docs/measured/grid/run-2026-12-21/determinism.json.

    python docs/measured/grid/determinism_check.py eval/dino-c42a8665/seed2/button-press-topdown-v3
    python docs/measured/grid/determinism_check.py --retrain eval/robot-dift-c5311f0b/seed2/button-press-topdown-v3

Without --retrain, the cell's policy must be in runs/grid (its Stage II was recomputed in this root); with
it, the Stage II is retrained into runs/determinism/ from this root's demos and Stage I (which must be there).
"""

import json
import sys
import time
from pathlib import Path

import torch

from robot_dift.grid.archive import outcomes
from robot_dift.grid.jobs import run_eval, run_train
from robot_dift.grid.plan import GridPlan, UnionPlan
from robot_dift.grid.runner import weights_sha256
from robot_dift.grid.spec import load_spec
from robot_dift.io_utils import write_json_atomic

torch.set_num_threads(1)
retrain = "--retrain" in sys.argv
name = [a for a in sys.argv[1:] if a != "--retrain"][0]
plan = UnionPlan([GridPlan(load_spec(s), "runs/grid") for s in ("cpu-table1", "cpu-table2")])
job, scratch = plan.jobs[name], Path("runs/determinism")
train = plan.jobs[job.deps[0]]
t0 = time.time()
policy = Path(job.params["policy"])
if retrain:
    run_train(train.params, scratch / train.name)
    policy = scratch / train.name / "policy"
out = scratch / name
run_eval({**job.params, "policy": str(policy)}, out)
now, archived = outcomes(out), outcomes(Path("docs/measured/grid/cells") / name)
result = {
    "cell": name,
    "policy": "retrained in runs/determinism" if retrain else f"runs/grid ({train.name})",
    "episodes": len(now),
    "identical_records": sum(a == b for a, b in zip(now, archived, strict=True)),
    "successes_now": sum(bool(r[3]) for r in now),
    "successes_archived": sum(bool(r[3]) for r in archived),
    "policy_sha256": weights_sha256(policy),
    "ran_at": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
    "wall_s": round(time.time() - t0, 1),
}
print(json.dumps(result))
path = Path("docs/measured/grid/run-2026-12-21/determinism.json")
records = json.loads(path.read_text()) if path.is_file() else []
write_json_atomic(path, [*records, result])
