"""A copy of a grid's finished cells outside its root, to commit: a fresh checkout resumes from it.

    robot-dift grid --spec cpu-table1 --out runs/grid --archive docs/measured/grid/cells

A grid root holds checkpoints and caches (gigabytes, never committed) beside the cells' episode
records (kilobytes). `--archive DIR` keeps the records apart, under the same names as in the root:

    DIR/eval/<arm>-<h>/seed<k>/<task>/{results.json, episodes.jsonl, eval_config.json}
    DIR/timings.json        wall time, machine load and weights' digest of every job that made them
                            (a job run again in a later root: its record's `reruns`)

Before a run, every cell of the plan that the root lacks is restored from DIR, so a cell computed
on another machine, or in a root since deleted, is not computed again; the training jobs that only
those cells needed are not run either (`GridPlan.pending`). While the grid runs, each finished cell
is saved to DIR (never over a cell DIR already holds). A restored cell must match its job: the same name (which hashes the arm's training),
the episode count, and the evaluation settings its records were made with, or it is refused by name.
Saves into DIR take a lock on the folder (`archive_lock`): a running grid and a `--report --archive`
beside it both save, and both rewrite DIR/timings.json.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import sys
from collections.abc import Iterator
from pathlib import Path

from robot_dift.eval.records import read_records
from robot_dift.grid.plan import GridPlan, Job, UnionPlan
from robot_dift.io_utils import write_bytes_atomic, write_json_atomic

CELL_FILES = ("episodes.jsonl", "eval_config.json", "results.json")  # results.json last: it marks done
# the eval job's parameters its records' eval_config.json must show
_SETTINGS = ("seed", "max_steps", "policy_name")
TIMINGS = "timings.json"


@contextlib.contextmanager
def archive_lock(archive: Path) -> Iterator[None]:
    """Hold an exclusive lock on the archive folder itself (flock on its descriptor: no lock file to
    commit by mistake), waiting for another process's save to end. Saving reads and rewrites
    timings.json; two savers at once would lose each other's records."""
    archive.mkdir(parents=True, exist_ok=True)
    fd = os.open(archive, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # closing the descriptor releases the lock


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


def _copy(src: Path, dst: Path) -> None:
    for name in CELL_FILES:  # results.json last: a copy cut short is not a finished cell
        write_bytes_atomic(dst / name, (src / name).read_bytes())


def _restore_timings(src: Path, dst: Path, names: set[str]) -> None:
    """Archive -> root: the archived record of every job the root has no record of, marked `restored`
    (another root's run; the runner replaces it when it runs the job here)."""
    if not src.is_file():
        return
    have = json.loads(dst.read_text()) if dst.is_file() else {}
    add = {
        k: {**v, "restored": True}
        for k, v in json.loads(src.read_text()).items()
        if k in names and k not in have
    }
    if add:
        write_json_atomic(dst, {**have, **add})


def _same_run(a: dict, b: dict) -> bool:
    return (a.get("finished_at"), a.get("wall_s")) == (b.get("finished_at"), b.get("wall_s"))


def _save_timings(src: Path, dst: Path, names: set[str]) -> None:
    """Root -> archive. A job's first record stays; a later run of the same job (its root was lost, say)
    is added to that record's `reruns`, and where two of its runs' weights differ (`weights_sha256`) it
    is said on stderr: the cells archived from each come from different weights. A digest recorded
    after the fact (a runner's start fills in those its records lack) joins the record it belongs to."""
    if not src.is_file():
        return
    have = json.loads(dst.read_text()) if dst.is_file() else {}
    changed = False
    for name, entry in json.loads(src.read_text()).items():
        if name not in names or entry.get("restored"):  # restored: the archive's own record
            continue
        entry = {k: v for k, v in entry.items() if k != "reruns"}
        first = have.get(name)
        if first is None:
            have[name], changed = entry, True
            continue
        runs = [first, *first.get("reruns", [])]
        same = next((r for r in runs if _same_run(r, entry)), None)
        if same is None:
            first.setdefault("reruns", []).append(entry)
            changed = True
        elif "weights_sha256" in entry and "weights_sha256" not in same:
            same["weights_sha256"], changed = entry["weights_sha256"], True
        else:
            continue
        digest = entry.get("weights_sha256")
        other = next((r for r in runs if r.get("weights_sha256") not in (None, digest)), None)
        if digest and other is not None:
            print(
                f"grid archive: {name} run at {entry.get('finished_at')} made other weights than its run "
                f"at {other.get('finished_at')} (sha256 {digest[:12]} vs {other['weights_sha256'][:12]}): "
                f"cells archived from each come from different weights",
                file=sys.stderr,
            )
    if changed:
        write_json_atomic(dst, have)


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
    _restore_timings(archive / TIMINGS, plan.root / TIMINGS, set(plan.jobs))
    return jobs


def outcomes(folder: Path) -> list[tuple]:
    """A cell's episodes as (task, episode, layout, success, steps): its records less their timing."""
    keys = ("task", "episode", "layout_seed", "success", "first_success_step", "steps")
    return sorted(tuple(r.get(k) for k in keys) for r in read_records(folder))


def save_cells(plan: GridPlan | UnionPlan, archive: str | Path) -> list[Job]:
    """Copy into the archive every finished cell of the root it lacks; returns those jobs. An archived
    cell is never overwritten: a root's cell whose episodes came out otherwise (the same job run on
    another machine, say) is reported on stderr, and the archived copy kept."""
    archive = Path(archive)
    with archive_lock(archive):
        return _save_cells(plan, archive)


def _save_cells(plan: GridPlan | UnionPlan, archive: Path) -> list[Job]:
    saved, conflicts = [], set()
    for job in _evals(plan):
        if not job.done(plan.root):
            continue
        if not job.done(archive):
            _copy(job.out(plan.root), job.out(archive))
            saved.append(job)
        elif outcomes(job.out(plan.root)) != outcomes(job.out(archive)):
            conflicts.add(job.name)
            print(
                f"grid archive: {job.name} in {plan.root} differs from its copy in {archive} (episodes "
                f"with another outcome); the archived copy is kept: move one aside to keep the other",
                file=sys.stderr,
            )
    _save_timings(plan.root / TIMINGS, archive / TIMINGS, set(plan.jobs) - conflicts)
    return saved
