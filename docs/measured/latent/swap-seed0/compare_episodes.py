"""Episode-by-episode comparison of the swapped policy's evaluation with the grid's cells of the policy it came from.

python docs/measured/latent/swap-seed0/compare_episodes.py runs/swap/eval-seed0 runs/grid/eval/robot-dift-21b2c00a/seed0
"""

import json
import sys
from pathlib import Path

swap_dir, grid_dir = Path(sys.argv[1]), Path(sys.argv[2])
swap = {(r["task"], r["episode"]): r for r in map(json.loads, open(swap_dir / "episodes.jsonl"))}
n = same_success = same_steps = 0
for task_dir in sorted(p for p in grid_dir.iterdir() if (p / "episodes.jsonl").is_file()):
    for r in map(json.loads, open(task_dir / "episodes.jsonl")):
        s = swap[(r["task"], r["episode"])]
        assert s["layout_seed"] == r["layout_seed"], "not the same held-out layout"
        n += 1
        same_success += s["success"] == r["success"]
        same_steps += s["steps"] == r["steps"]
print(json.dumps({"episodes": n, "same_success": same_success, "same_steps": same_steps}))
