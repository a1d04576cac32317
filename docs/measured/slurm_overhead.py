"""A grid run's overhead on Slurm against the local executor: the same tiny spec (tests/test_slurm.py's:
2 arms x 1 task x 2 seeds x 3 episodes, 9 jobs) under `--executor local` (2 lanes) and `--executor
slurm` (followed, not detached) into fresh roots, back to back, with the machine's load beside each.
Needs a Slurm whose node has as many CPUs as the local lanes (scripts/slurm-local.sh start: 2).

    nice -n 19 .venv/bin/python docs/measured/slurm_overhead.py --work /tmp/slurm_overhead \\
        --json docs/measured/slurm_overhead.json

`--pairs 2` runs local, slurm, slurm, local (each order once, so a drift of the load between runs
falls on both). Every run's episode records are checked equal to the first local run's. Writes the
wall times, each job's wall time (and on Slurm its submission-to-start time), the load, the CPU and
the exact commands to --json; prints a table.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path

from robot_dift.grid.runner import episode_records
from robot_dift.io_utils import write_json_atomic

SPEC = """\
name = "slurm-tiny"
seeds = [0, 1]
reference = "resnet"
[tasks]
target = ["handle-press-v3"]
[data]
image_size = 32
pretrain_episodes = 1
target_episodes = 1
[budgets]
stage2_steps = 2
stage2_batch = 4
ddim_steps = 2
[eval]
episodes = 3
max_steps = 16
batch_episodes = 3
[[arms]]
name = "resnet"
encoder = "resnet18-gn"
readout = "native"
encoder_options = { width = 16 }
[[arms]]
name = "resnet32"
encoder = "resnet18-gn"
readout = "native"
encoder_options = { width = 32 }
"""


def machine() -> dict:
    import torch

    model = next(
        (line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
         if line.startswith("model name")),
        platform.processor(),
    )  # fmt: skip
    return {
        "cpu": model,
        "cpu_count": os.cpu_count(),
        "torch_cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "python": platform.python_version(),
        "slurm": subprocess.run(["sinfo", "--version"], capture_output=True, text=True).stdout.strip(),
    }


def run_once(spec: Path, root: Path, executor: str, nice: int) -> dict:
    if root.exists():
        shutil.rmtree(root)
    cmd = ["nice", "-n", str(nice), sys.executable, "-m", "robot_dift.cli", "grid", "--spec", str(spec),
           "--out", str(root), "--executor", executor]  # fmt: skip
    load0 = os.getloadavg()
    t0 = time.perf_counter()
    res = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if res.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)}: exit {res.returncode}\n{res.stdout[-3000:]}{res.stderr[-3000:]}")
    timings = json.loads((root / "timings.json").read_text())
    jobs = {
        name: {
            k: t.get(k) for k in ("kind", "wall_s", "submitted_to_start_s", "node") if t.get(k) is not None
        }
        for name, t in sorted(timings.items())
    }
    return {
        "executor": executor,
        "command": " ".join(cmd[3:]).replace(sys.executable, "python"),
        "wall_s": round(wall, 1),
        "load_1_5_15_at_start": [round(x, 2) for x in load0],
        "load_1_5_15_at_end": [round(x, 2) for x in os.getloadavg()],
        "summed_job_wall_s": round(sum(t["wall_s"] for t in timings.values()), 1),
        "jobs": jobs,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", required=True, help="a scratch folder (its roots are replaced)")
    ap.add_argument("--json", help="write the figures here")
    ap.add_argument("--pairs", type=int, default=1, help="1: local, slurm; 2: local, slurm, slurm, local")
    ap.add_argument("--nice", type=int, default=19, help="the grid commands' nice value (default 19)")
    args = ap.parse_args(argv)
    if args.pairs not in (1, 2):
        ap.error(f"--pairs {args.pairs}: allowed 1 or 2")
    up = (
        subprocess.run(["sinfo", "-h", "-o", "%T"], capture_output=True, text=True)
        if shutil.which("sinfo")
        else None
    )
    if (
        up is None
        or up.returncode != 0
        or not any(s.startswith(("idle", "mixed")) for s in up.stdout.split())
    ):
        ap.error("no Slurm node up (sinfo): start one first (sudo bash scripts/slurm-local.sh start)")
    work = Path(args.work).resolve()
    work.mkdir(parents=True, exist_ok=True)
    spec = work / "tiny.toml"
    spec.write_text(SPEC)
    order = ["local", "slurm"] if args.pairs == 1 else ["local", "slurm", "slurm", "local"]
    runs, reference = [], None
    started = time.strftime("%Y-%m-%d %H:%M:%S %Z")
    for i, executor in enumerate(order):
        run = run_once(spec, work / f"{i}-{executor}", executor, args.nice)
        records = episode_records(work / f"{i}-{executor}")
        reference = records if reference is None else reference
        run["records_equal_first_local"] = records == reference and len(records) == 4
        runs.append(run)
        print(f"{executor:<6} {run['wall_s']:7.1f} s  load {run['load_1_5_15_at_start']} -> "
              f"{run['load_1_5_15_at_end']}  records equal: {run['records_equal_first_local']}", flush=True)  # fmt: skip
    mean = {e: sum(r["wall_s"] for r in runs if r["executor"] == e) / order.count(e) for e in set(order)}
    result = {
        "what": "wall time of the tiny grid (9 jobs) under each executor, fresh roots, back to back",
        "started": started,
        "script": "python docs/measured/slurm_overhead.py " + " ".join(argv or sys.argv[1:]),
        "machine": machine(),
        "spec": SPEC,
        "runs": runs,
        "mean_wall_s": {e: round(v, 1) for e, v in sorted(mean.items())},
        "slurm_minus_local_s": round(mean["slurm"] - mean["local"], 1),
        "slurm_over_local": round(mean["slurm"] / mean["local"], 3),
    }
    print(f"slurm - local: {result['slurm_minus_local_s']:+.1f} s ({result['slurm_over_local']:.2f}x)")
    if args.json:
        write_json_atomic(Path(args.json), result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
