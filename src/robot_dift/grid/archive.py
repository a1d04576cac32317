"""A copy of a grid's finished cells outside its root, to commit: a fresh checkout resumes from it.

    robot-dift grid --spec cpu-table1 --out runs/grid --archive docs/measured/grid/cells

A grid root holds checkpoints and caches (gigabytes, never committed) beside the cells' episode
records (kilobytes). `--archive DIR` keeps the records apart, under the same names as in the root:

    DIR/eval/<arm>-<h>/seed<k>/<task>/{results.json, episodes.jsonl, eval_config.json}
    DIR/timings.json        wall time and machine load of every job that made them

Before a run, every cell of the plan that the root lacks is restored from DIR, so a cell computed
on another machine, or in a root since deleted, is not computed again; the training jobs that only
those cells needed are not run either (`GridPlan.pending`). While the grid runs, each finished cell
is saved to DIR. A restored cell must match its job: the same name (which hashes the arm's training),
the episode count, and the evaluation settings its records were made with, or it is refused by name.
"""

from __future__ import annotations

import json
from pathlib import Path

from robot_dift.grid.plan import GridPlan, Job, UnionPlan
from robot_dift.io_utils import write_bytes_atomic, write_json_atomic

CELL_FILES = ("episodes.jsonl", "eval_config.json", "results.json")  # results.json last: it marks done
# the eval job's parameters its records' eval_config.json must show
_SETTINGS = ("seed", "max_steps", "policy_name")
TIMINGS = "timings.json"


class ArchiveError(ValueError):
    """An archived cell does not match the job of the same name."""


def _evals(plan: GridPlan | UnionPlan) -> list[Job]:
    return [job for job in plan.jobs.values() if job.kind == "eval"]


def _check(job: Job, folder: Path) -> None:
    missing = [f for f in CELL_FILES if not (folder / f).is_file()]
    if missing:
        raise ArchiveError(f"archived cell {folder} lacks {', '.join(missing)}")
    results = json.loads((folder / "results.json").read_text())
    if results.get("episodes_found") != job.params["episodes"]:
        raise ArchiveError(
            f"archived cell {folder} has {results.get('episodes_found')} episodes; "
            f"the spec asks for {job.params['episodes']}"
        )
    settings = json.loads((folder / "eval_config.json").read_text())
    diff = {k: (settings.get(k), job.params[k]) for k in _SETTINGS if settings.get(k) != job.params[k]}
    if diff:
        changes = ", ".join(f"{k}: archived {a!r} vs spec {b!r}" for k, (a, b) in diff.items())
        raise ArchiveError(f"archived cell {folder} was evaluated with other settings ({changes})")


def _copy(src: Path, dst: Path) -> bool:
    """Copy the cell's files; True when something changed."""
    changed = False
    for name in CELL_FILES:
        data = (src / name).read_bytes()
        if not (dst / name).is_file() or (dst / name).read_bytes() != data:
            write_bytes_atomic(dst / name, data)
            changed = True
    return changed


def _merge_timings(src: Path, dst: Path, names: set[str], overwrite: bool) -> None:
    if not src.is_file():
        return
    have = json.loads(dst.read_text()) if dst.is_file() else {}
    add = {
        k: v for k, v in json.loads(src.read_text()).items() if k in names and (overwrite or k not in have)
    }
    if add:
        write_json_atomic(dst, {**have, **add})


def restorable(plan: GridPlan | UnionPlan, archive: str | Path) -> list[Job]:
    """The plan's cells the root lacks and the archive holds (checked against their jobs)."""
    archive = Path(archive)
    found = []
    for job in _evals(plan):
        if job.done(plan.root) or not job.done(archive):
            continue
        _check(job, job.out(archive))
        found.append(job)
    return found


def restore_cells(plan: GridPlan | UnionPlan, archive: str | Path) -> list[Job]:
    """Copy into the root every cell it lacks that the archive holds; returns their jobs."""
    archive = Path(archive)
    jobs = restorable(plan, archive)
    for job in jobs:
        _copy(job.out(archive), job.out(plan.root))
        if not job.done(plan.root):  # _check passed, so this is a bug, not bad input
            raise RuntimeError(f"restored cell {job.name} is not complete in {plan.root}")
    _merge_timings(archive / TIMINGS, plan.root / TIMINGS, {j.name for j in plan.jobs.values()}, False)
    return jobs


def save_cells(plan: GridPlan | UnionPlan, archive: str | Path) -> list[Job]:
    """Copy every finished cell of the root into the archive; returns the jobs whose files changed."""
    archive = Path(archive)
    saved = [
        job for job in _evals(plan) if job.done(plan.root) and _copy(job.out(plan.root), job.out(archive))
    ]
    _merge_timings(plan.root / TIMINGS, archive / TIMINGS, set(plan.jobs), True)
    return saved
