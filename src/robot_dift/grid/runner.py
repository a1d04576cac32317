"""Run a grid plan in parallel lanes, resumably: finished jobs are never recomputed.

Each job runs in its own process (`python -m robot_dift.grid.jobs`), one torch thread per lane, its
output in `<root>/logs/<job>.log`. A job starts when its dependencies are done and enough lanes
are free (demonstrations take two: their two simulator workers). A failed job is reported with
its log's tail; the jobs that need it are skipped, every other job still runs. The report is
rebuilt from the records on disk each time a cell finishes, so a long run shows results as they
land. One runner per root at a time (a lock file).
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import subprocess
import sys
import time
from collections import Counter
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from robot_dift.encoders import get_spec
from robot_dift.errors import UserFacingError
from robot_dift.eval.records import RECORDS
from robot_dift.grid.plan import GridPlan, Job
from robot_dift.io_utils import write_json_atomic


class GridLockedError(UserFacingError, RuntimeError):
    """Another grid runner holds this root."""


@contextmanager
def root_lock(root: Path) -> Iterator[None]:
    """One writer per grid root (a runner, or a restore from an archive) at a time."""
    root.mkdir(parents=True, exist_ok=True)
    lock = open(root / ".lock", "w")  # noqa: SIM115
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        lock.close()
        raise GridLockedError(
            f"another grid runner is using {root}; wait for it or use another --out"
        ) from None
    try:
        yield
    finally:
        fcntl.flock(lock, fcntl.LOCK_UN)
        lock.close()


def _log(msg: str) -> None:
    print(f"[grid {time.strftime('%H:%M:%S')}] {msg}", flush=True)


class GridRunner:
    def __init__(
        self, plan: GridPlan, lanes: int = 2, on_cell: Callable[[], None] | None = None, poll_s: float = 2.0
    ):
        if lanes < 1:
            raise ValueError(f"lanes={lanes} must be >= 1")
        self.plan, self.lanes, self.on_cell, self.poll_s = plan, lanes, on_cell, poll_s
        self.root = plan.root
        self.failed: dict[str, str] = {}
        self.timings_file = self.root / "timings.json"  # per finished job: wall time and machine load

    def _record_timing(self, job: Job, started: float, load_start: tuple[float, float, float]) -> None:
        timings = load_json(self.timings_file) if self.timings_file.is_file() else {}
        timings[job.name] = {
            "kind": job.kind,
            "wall_s": round(time.perf_counter() - started, 1),
            "finished_at": time.strftime("%Y-%m-%d %H:%M:%S"),
            "load_1min_at_start": round(load_start[0], 2),
            "load_1min_at_end": round(os.getloadavg()[0], 2),
            "lanes": self.lanes,
            "cpu_count": os.cpu_count(),
            **_digest(job, self.root),
        }
        write_json_atomic(self.timings_file, timings)

    def _backfill_digests(self, done: set[str]) -> None:
        """Record the weights' digest of finished jobs whose timing predates digests. A record restored
        from an archive is another root's run: this root's weights say nothing about it."""
        timings = load_json(self.timings_file) if self.timings_file.is_file() else {}
        add = {}
        for name in done:
            entry = timings.get(name)
            if entry is not None and "weights_sha256" not in entry and not entry.get("restored"):
                digest = _digest(self.plan.jobs[name], self.root)
                if digest:
                    add[name] = {**timings[name], **digest}
        if add:
            write_json_atomic(self.timings_file, {**timings, **add})

    def _launch(self, job: Job) -> subprocess.Popen:
        spec_file = write_job_file(job, self.root)
        log = log_file(job, self.root)
        log.parent.mkdir(parents=True, exist_ok=True)
        env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "LP_NUM_THREADS": "1"}
        f = open(log, "a")  # noqa: SIM115 - closed when the process ends
        f.write(f"\n=== {time.strftime('%Y-%m-%d %H:%M:%S')} start {job.name}\n")
        f.flush()
        proc = subprocess.Popen(
            job_command(spec_file),
            stdout=f,
            stderr=subprocess.STDOUT,
            env=env,
        )
        proc._log = (f, log)  # type: ignore[attr-defined]
        return proc

    def run(self) -> dict:
        with root_lock(self.root):
            return self._run()

    def status(self) -> list[JobStatus]:
        """Every job's state as the disk shows it (the local runner's jobs are its own children)."""
        timings = load_json(self.timings_file) if self.timings_file.is_file() else {}
        rows = []
        for name, job in self.plan.jobs.items():
            done = job.done(self.root)
            wall = timings.get(name, {}).get("wall_s") if done else None
            log = log_file(job, self.root)
            rows.append(JobStatus(name, "done" if done else "not started", wall_s=wall, log=str(log)))
        return rows

    def cancel(self) -> list[str]:
        raise ValueError(
            "--cancel: the local executor's jobs are its own child processes; stop its runner (Ctrl-C) "
            "and re-run the command to resume"
        )

    def _run(self) -> dict:
        jobs = self.plan.jobs
        done = {name for name, job in jobs.items() if job.done(self.root)}
        todo = [job.name for job in self.plan.pending()]  # unfinished cells and what they need
        self._backfill_digests(done)
        unneeded = len(jobs) - len(done) - len(todo)
        _log(
            f"{len(done)} of {len(jobs)} jobs already done, {len(todo)} to run in {self.lanes} lane(s)"
            + (f" ({unneeded} not needed: only finished cells use them)" if unneeded else "")
        )
        # per running job: its process, start time, load at start, and whether it resumes earlier work
        running: dict[str, tuple[subprocess.Popen, float, tuple[float, float, float], bool]] = {}
        blocked: set[str] = set()
        pace: dict[str, list[tuple[float, float]]] = {}  # per pace_key: (estimate, wall) of this run's jobs
        t0 = time.perf_counter()
        while todo or running:
            for name, (proc, started, load_start, resumed) in list(running.items()):
                rc = proc.poll()
                if rc is None:
                    continue
                f, log = proc._log  # type: ignore[attr-defined]
                f.close()
                del running[name]
                job = jobs[name]
                if rc == 0 and job.done(self.root):
                    done.add(name)
                    self._record_timing(job, started, load_start)
                    wall = time.perf_counter() - started
                    if not resumed:  # a resumed job ran only its rest: its wall time would skew the pace
                        pace.setdefault(pace_key(job), []).append((job.estimate_s, wall))
                    left = remaining_s([jobs[n] for n in (*todo, *running)], pace, self.lanes)
                    _log(
                        f"done {name} in {wall:.0f} s{' (resumed; not counted in the pace)' if resumed else ''}"
                        f" ({len(done)}/{len(jobs)}; ~{left / 3600:.1f} h left at this run's pace)"
                    )
                    if job.cells and self.on_cell is not None:
                        self.on_cell()
                else:
                    tail = log.read_text()[-2000:] if log.exists() else ""
                    self.failed[name] = f"exit {rc}: {tail}"
                    _log(f"FAILED {name} (exit {rc}); log {log}\n{tail[-800:]}")
            for name in list(todo):
                if any(dep in self.failed or dep in blocked for dep in jobs[name].deps):
                    blocked.add(name)
                    todo.remove(name)
            busy = sum(jobs[n].lanes for n in running)
            for name in list(todo):
                job = jobs[name]
                if all(dep in done for dep in job.deps) and busy + min(job.lanes, self.lanes) <= self.lanes:
                    todo.remove(name)
                    resumed = has_partial_work(job, self.root)  # before the launch makes its folder
                    running[name] = (self._launch(job), time.perf_counter(), os.getloadavg(), resumed)
                    busy += min(job.lanes, self.lanes)
                    _log(f"start {name}")
            if todo and not running and not any(all(d in done for d in jobs[n].deps) for n in todo):
                raise RuntimeError(f"grid cannot progress: {todo[:5]} wait on jobs that will not finish")
            time.sleep(self.poll_s)
        return {
            "jobs": len(jobs),
            "done": len(done),
            "failed": dict(self.failed),
            "skipped": sorted(blocked),
            "wall_seconds": time.perf_counter() - t0,
        }


def safe_name(name: str) -> str:
    """A job's name as one file name (its folders joined by '__')."""
    return name.replace("/", "__")


def write_job_file(job: Job, root: Path) -> Path:
    """The job's complete description, `<root>/jobs/<job>.json`, that `python -m robot_dift.grid.jobs` runs."""
    spec_file = root / "jobs" / f"{safe_name(job.name)}.json"
    write_json_atomic(
        spec_file, {"name": job.name, "kind": job.kind, "params": job.params, "out": str(job.out(root))}
    )
    return spec_file


def log_file(job: Job, root: Path) -> Path:
    return root / "logs" / f"{safe_name(job.name)}.log"


def job_command(spec_file: Path) -> list[str]:
    return [sys.executable, "-m", "robot_dift.grid.jobs", str(spec_file)]


@dataclass
class JobStatus:
    """One row of `robot-dift grid --status`."""

    name: str
    state: str  # done | queued | running | failed | cancelled | blocked | not started | ...
    slurm_id: str = ""
    node: str = ""
    wall_s: float | None = None
    log: str = ""
    note: str = ""


def format_status(rows: list[JobStatus], root: Path) -> str:
    """The rows as a table (wall time as h:mm:ss) and a count per state."""

    def wall(s: float | None) -> str:
        if s is None:
            return ""
        s = int(s)
        return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"

    header = ("job", "state", "slurm id", "node", "wall", "log")
    table = [header] + [
        (r.name, r.state + (f" ({r.note})" if r.note else ""), r.slurm_id, r.node, wall(r.wall_s), r.log)
        for r in rows
    ]
    widths = [max(len(row[i]) for row in table) for i in range(len(header) - 1)]
    lines = [
        "  ".join(c.ljust(w) for c, w in zip(row[:-1], widths, strict=True)) + "  " + row[-1] for row in table
    ]
    counts = Counter(r.state for r in rows)
    lines.append(
        f"{len(rows)} jobs in {root}: " + ", ".join(f"{n} {state}" for state, n in counts.most_common())
    )
    return "\n".join(lines)


def pace_key(job: Job) -> str:
    """Jobs whose estimates err alike: one kind, and for training one stage and what it exports (a
    Stage I step runs the Teacher, a frozen Stage II step reads cached maps, direct fine-tuning and a
    trained encoder's Stage II train the encoder: their estimates are off by different factors)."""
    if job.kind != "train":
        return job.kind
    trains = job.params.get("stage") == "stage1" or get_spec(job.params["encoder"]).stage2 == "train"
    return f"train/{job.params.get('stage')}/{job.params.get('export')}/{'train' if trains else 'frozen'}"


def has_partial_work(job: Job, root: Path) -> bool:
    """Whether an unfinished job left work on disk that its next run resumes from: finished episodes
    (eval), complete checkpoints (train, latent; teacher and dino in the phases of their `<out>.partial/`),
    or demonstration shards (demos). An empty start (a folder, a frame cache) is not."""
    # lazy: the modules that own these layouts (the trainer's, the pretraining commands') import torch
    from robot_dift.sim.demos import shard_dir_of
    from robot_dift.teacher.workdir import work_dir_of
    from robot_dift.train.runner import checkpoint_dirs

    out = job.out(root)
    if job.kind == "eval":
        episodes = out / RECORDS
        return episodes.is_file() and episodes.stat().st_size > 0
    if job.kind in ("train", "latent", "vla"):
        return bool(checkpoint_dirs(out))
    if job.kind in ("teacher", "dino"):
        work = work_dir_of(out)
        return work.is_dir() and any(p.is_dir() and checkpoint_dirs(p) for p in work.iterdir())
    if job.kind == "demos":
        shards = shard_dir_of(job.params["out"])
        return shards.is_dir() and any(shards.iterdir())
    raise ValueError(f"unknown job kind {job.kind!r}")


def remaining_s(jobs: list[Job], pace: dict[str, list[tuple[float, float]]], lanes: int) -> float:
    """Wall seconds left: each job's plan estimate, scaled by how long this run's finished jobs of its
    pace_key took against theirs (the estimates are calibrated at one machine load; a run sees its own)."""

    def scale(pairs: list[tuple[float, float]]) -> float | None:
        est = sum(e for e, _ in pairs)
        return sum(w for _, w in pairs) / est if est > 0 else None

    overall = scale([p for pairs in pace.values() for p in pairs]) or 1.0
    factor = {kind: scale(pairs) or overall for kind, pairs in pace.items()}
    return sum(j.estimate_s * j.lanes * factor.get(pace_key(j), overall) for j in jobs) / max(1, lanes)


def weights_sha256(folder: Path) -> str:
    """One SHA-256 over a folder's weight files (their relative paths and bytes, sorted by path): two
    runs of a job made the same weights exactly when their digests agree."""
    digest = hashlib.sha256()
    for path in sorted(p for p in folder.rglob("*") if p.is_file() and p.suffix in _WEIGHT_SUFFIXES):
        digest.update(path.relative_to(folder).as_posix().encode() + b"\0")
        with open(path, "rb") as f:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                digest.update(chunk)
    return digest.hexdigest()


_WEIGHT_SUFFIXES = (".safetensors", ".bin", ".pt")


def episode_records(root: Path) -> dict[str, list[dict]]:
    """Every cell's episode records under a grid root ({cell folder: rows}), each episode's wall time
    left out: two roots whose cells were computed alike give equal answers, whichever executor ran them."""
    out = {}
    for path in sorted((root / "eval").rglob("episodes.jsonl")):
        rows = [json.loads(line) for line in path.read_text().splitlines()]
        out[path.parent.relative_to(root).as_posix()] = [
            {k: v for k, v in r.items() if k != "seconds"} for r in rows
        ]
    return out


def _digest(job: Job, root: Path) -> dict[str, str]:
    folder = job.weights(root)
    if folder is None or not folder.is_dir():
        return {}
    try:
        return {"weights_sha256": weights_sha256(folder)}
    except OSError as e:  # a record without its digest, not a runner stopped with lanes running
        _log(f"could not digest {folder} for {job.name}: {e}")
        return {}


def write_status(root: Path, status: dict) -> None:
    write_json_atomic(root / "run_status.json", {**status, "finished_at": time.strftime("%Y-%m-%d %H:%M:%S")})


def load_json(path: Path) -> dict:
    return json.loads(path.read_text())
