"""Who runs a grid's ready jobs. The planner, the job names, the archive and the report do not change;
an executor takes a plan's pending jobs and runs each as `python -m robot_dift.grid.jobs JOB.json`.

    local   the lanes runner (grid/runner.py): subprocesses on this machine, the default; needs nothing
    slurm   every job a Slurm job through submitit (grid/executors/slurm.py), the graph submitted with
            afterok dependencies; needs `pip install 'robot-dift[slurm]'` and a Slurm login node

Both answer the same three calls: `run()` (run or follow the pending jobs to the end, resumable;
returns {"jobs", "done", "failed", "skipped", "wall_seconds"}), `status()` (a `JobStatus` per job) and
`cancel()` (stop the grid's queued and running jobs; the local runner's are its own children).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

from robot_dift.grid.runner import GridRunner, JobStatus

EXECUTORS = ("local", "slurm")


class Executor(Protocol):
    def run(self) -> dict[str, Any]: ...

    def status(self) -> list[JobStatus]: ...

    def cancel(self) -> list[str]: ...


def make_executor(
    name: str,
    plan,
    *,
    lanes: int = 2,
    on_cell: Callable[[], None] | None = None,
    detach: bool = False,
    resources: dict[str, Any] | None = None,
) -> Executor:
    """`name` (local | slurm) for `plan`; `detach` and `resources` (the `--slurm-*` overrides) are Slurm's."""
    if name == "local":
        if detach:
            raise ValueError(
                "--detach: only with --executor slurm (the local runner's jobs are its children)"
            )
        return GridRunner(plan, lanes, on_cell=on_cell)
    if name == "slurm":
        from robot_dift.grid.executors.slurm import SlurmExecutor  # lazy: imports submitit when it runs

        return SlurmExecutor(plan, on_cell=on_cell, detach=detach, overrides=resources or {})
    raise ValueError(f"--executor {name!r}; allowed: {', '.join(EXECUTORS)}")
