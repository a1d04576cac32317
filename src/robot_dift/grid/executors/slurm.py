"""The grid on Slurm: every pending job a Slurm job (submitit), the whole graph submitted at once with
`afterok` dependencies, so the cluster starts each job as soon as what it needs is done and no process
has to stay alive on the login node (`--detach`). Without `--detach` the command follows the jobs,
rebuilds the report as cells land and reports failures as the local runner does.

Under the grid root (on storage every node shares):

    slurm/jobs.json                 each job's Slurm ids, newest last, and when each was submitted
    slurm/<job>/                    submitit's files: <id>_submission.sh, <id>_0_log.out, result pickles
    slurm/<job>/records/<id>.<restart>.json   what the job's run left: node, start, end, exit code, memory
    logs/<job>.log                  the job's own output, as locally, each run headed by its Slurm id
    jobs/<job>.json                 the job's description (`python -m robot_dift.grid.jobs`)
    timings.json                    per finished job: wall, node, submission-to-start (written by the
                                    following command; for a detached grid by --status or the next run)

A re-run asks Slurm about every recorded id (squeue; sacct where accounting is on) and never submits a
job again while it is queued or running; a job that failed, was cancelled, timed out or was preempted
(and not requeued) is submitted again and resumes from its checkpoints. A job Slurm signals before
its time limit (or preempts) requeues itself under the same id and resumes by itself. A failed job's
log tail is reported and the jobs that need it are cancelled, as the local runner skips them.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from robot_dift.grid.plan import Job
from robot_dift.grid.resources import Resources, resource_kind
from robot_dift.grid.runner import (
    GridLockedError,
    JobStatus,
    _digest,
    _log,
    job_command,
    load_json,
    log_file,
    root_lock,
    safe_name,
    write_job_file,
)
from robot_dift.io_utils import write_json_atomic
from robot_dift.launch.submit import (
    SBATCH_FIELDS,
    SlurmState,
    cancel,
    query,
    require_slurm,
    run_records,
    submit_command,
)

MIN_TIME_MIN = 10  # a job without time_min asks for 3x the plan's estimate, at least this


class SlurmExecutor:
    def __init__(
        self,
        plan,
        on_cell: Callable[[], None] | None = None,
        detach: bool = False,
        overrides: dict[str, Any] | None = None,
        poll_s: float = 5.0,
    ):
        self.plan, self.on_cell, self.detach, self.poll_s = plan, on_cell, detach, poll_s
        self.overrides = overrides or {}
        self.root = Path(plan.root).resolve()
        if self.root != Path(plan.root):
            raise ValueError(f"the Slurm executor needs an absolute grid root, got {plan.root}")
        self.folder = self.root / "slurm"
        self.records_file = self.folder / "jobs.json"
        self.timings_file = self.root / "timings.json"
        self._specs = {}  # job name -> the spec whose resources it reads (the first that plans it)
        for p in getattr(plan, "plans", [plan]):
            for name in p.jobs:
                self._specs.setdefault(name, p.spec)

    # -- what each job asks for -------------------------------------------------------------------
    def resources(self, job: Job) -> tuple[str, Resources]:
        kind = resource_kind(job.kind, job.params)
        spec_res = self._specs[job.name].resources.get(kind)
        res = spec_res if spec_res is not None else Resources(cpus=job.lanes)
        res = res.with_overrides(self.overrides)
        return kind, res

    def _time_min(self, job: Job, res: Resources) -> int:
        if res.time_min is not None:
            return res.time_min
        return max(MIN_TIME_MIN, math.ceil(3 * job.estimate_s / 60))

    # -- records ----------------------------------------------------------------------------------
    def _records(self) -> dict[str, dict]:
        return load_json(self.records_file) if self.records_file.is_file() else {}

    def _job_dir(self, name: str) -> Path:
        return self.folder / safe_name(name)

    def _run_records(self, name: str, job_id: str) -> list[dict]:
        """The records the job's runs under `job_id` left (one per restart), oldest first."""
        return run_records(self._job_dir(name), job_id)

    # -- submission -------------------------------------------------------------------------------
    def _submit(self, job: Job, dependency_ids: list[str]) -> str:
        kind, res = self.resources(job)
        return submit_command(
            self._job_dir(job.name),
            job_command(write_job_file(job, self.root)),
            name=job.name,
            cwd=str(self.root),
            log=log_file(job, self.root),
            tasks_per_node=res.tasks(kind),
            time_min=self._time_min(job, res),
            dependency="afterok:" + ":".join(dependency_ids) if dependency_ids else None,
            **{f: getattr(res, f) for f in SBATCH_FIELDS},
        )

    def _live(
        self, records: dict[str, dict], names: list[str]
    ) -> tuple[dict[str, str], dict[str, SlurmState]]:
        """{job: id} of the recorded jobs Slurm will still run, and Slurm's answer for every recorded id."""
        ids = {name: records[name]["ids"][-1] for name in names if records.get(name, {}).get("ids")}
        states = query(sorted(set(ids.values())))
        live = {name: i for name, i in ids.items() if i in states and states[i].live}
        never = [
            i
            for name, i in ids.items()
            if i in states and states[i].state in ("PENDING",) and not states[i].live
        ]
        cancel(never)  # waiting on a dependency that failed: it would never start; it is submitted again
        return live, states

    def submit_pending(self) -> tuple[dict[str, str], list[str]]:
        """Submit every pending job not already queued or running; returns ({job: id} of all the jobs
        the grid now waits on, the names submitted now)."""
        require_slurm()
        jobs = self.plan.jobs
        pending = [job.name for job in self.plan.pending()]
        records = self._records()
        active, _ = self._live(records, pending)
        submitted = []
        self.folder.mkdir(parents=True, exist_ok=True)
        for name in _topological(pending, jobs):
            if name in active:
                continue
            job = jobs[name]
            deps = [active[d] for d in job.deps if d in active]
            job_id = self._submit(job, deps)
            active[name] = job_id
            entry = records.setdefault(name, {"ids": [], "submitted_at": []})
            entry["ids"].append(job_id)
            entry["submitted_at"].append(time.time())
            write_json_atomic(self.records_file, records)  # after each: a crash loses no id
            submitted.append(name)
        return active, submitted

    # -- running ----------------------------------------------------------------------------------
    def run(self) -> dict[str, Any]:
        with root_lock(self.root):
            t0 = time.perf_counter()
            done = {name for name, job in self.plan.jobs.items() if job.done(self.root)}
            self._record_finished(done)  # jobs a detached submission (or a stopped follower) left
            active, submitted = self.submit_pending()
            kept = len(active) - len(submitted)
            _log(
                f"{len(done)} of {len(self.plan.jobs)} jobs already done; submitted {len(submitted)} to Slurm"
                + (f", {kept} already queued or running (not submitted again)" if kept else "")
                + f"; logs in {self.root / 'logs'}"
            )
            if self.detach:
                return {
                    "jobs": len(self.plan.jobs),
                    "done": len(done),
                    "submitted": submitted,
                    "waiting": dict(active),
                    "failed": {},
                    "skipped": [],
                    "wall_seconds": time.perf_counter() - t0,
                }
            try:
                return self._follow(active, done, t0)
            except KeyboardInterrupt:
                _log("stopped following; the jobs stay queued on Slurm (grid --status / --cancel)")
                raise

    def _follow(self, active: dict[str, str], done: set[str], t0: float) -> dict[str, Any]:
        jobs = self.plan.jobs
        failed: dict[str, str] = {}
        skipped: list[str] = []
        while active:
            states = query(sorted(active.values()))
            for name, job_id in list(active.items()):
                state = states.get(job_id)
                if name not in active or (state is not None and state.live):
                    continue
                del active[name]
                job = jobs[name]
                runs = self._run_records(name, job_id)
                rc = runs[-1]["exit_code"] if runs else None
                ok = job.done(self.root) and rc == 0 and (state is None or state.state == "COMPLETED")
                if ok:
                    done.add(name)
                    self._record_timing(job, job_id, runs)
                    _log(f"done {name} (slurm job {job_id} on {runs[-1]['node']}) ({len(done)}/{len(jobs)})")
                    if job.cells and self.on_cell is not None:
                        self.on_cell()
                    continue
                failed[name] = self._failure(job, job_id, state, rc)
                _log(f"FAILED {name}: {failed[name][-1200:]}")
                blocked = [n for n in active if _needs(jobs, n, name)]
                cancel([active[n] for n in blocked])
                for n in blocked:
                    del active[n]
                    skipped.append(n)
                if blocked:
                    _log(f"cancelled {len(blocked)} job(s) that need {name}: {', '.join(blocked)}")
            if active:
                time.sleep(self.poll_s)
        return {
            "jobs": len(jobs),
            "done": len(done),
            "failed": failed,
            "skipped": sorted(skipped),
            "wall_seconds": time.perf_counter() - t0,
        }

    def _failure(self, job: Job, job_id: str, state: SlurmState | None, rc: int | None) -> str:
        """Why the job did not finish, with the tail of its log."""
        what = state.state if state is not None else "ended (Slurm no longer knows it)"
        log = log_file(job, self.root)
        slurm_log = self._job_dir(job.name) / f"{job_id}_0_log.out"
        head = f"slurm job {job_id} {what}, exit {rc}; log {log}"
        if log.is_file() and f"slurm job {job_id} " in log.read_text():
            return f"{head}\n{log.read_text()[-2000:]}"
        if slurm_log.is_file():
            return f"{head}\n(submitit's log {slurm_log})\n{slurm_log.read_text()[-2000:]}"
        return (
            f"{head}\nthe job left no log under {self.root}: the grid root must be on a filesystem every "
            f"node shares (the job could not write {slurm_log.parent})"
        )

    def _record_timing(self, job: Job, job_id: str, runs: list[dict]) -> None:
        last = runs[-1]
        records = self._records().get(job.name, {})
        submitted = records.get("submitted_at", [None])[-1]
        first_start = runs[0]["started_at"]
        timings = load_json(self.timings_file) if self.timings_file.is_file() else {}
        timings[job.name] = {
            "kind": job.kind,
            "wall_s": round(last["ended_at"] - last["started_at"], 1),
            "finished_at": time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(last["ended_at"])),
            "load_1min_at_start": last["load_1min_at_start"],
            "load_1min_at_end": last["load_1min_at_end"],
            "executor": "slurm",
            "slurm_job_id": job_id,
            "slurm_submissions": len(records.get("ids", [])),
            "restarts": last.get("restart", 0),
            "node": last["node"],
            "tasks": last.get("tasks", 1),
            "cpus_per_task": self.resources(job)[1].cpus,
            "submitted_to_start_s": round(first_start - submitted, 1) if submitted else None,
            "max_rss_mb": last.get("max_rss_mb"),
            "cpu_count": last.get("cpu_count"),
            **_digest(job, self.root),
        }
        write_json_atomic(self.timings_file, timings)

    def _record_finished(self, done: set[str]) -> list[str]:
        """Record the timing of every done job whose latest Slurm job ended well and that timings.json
        does not hold under that id: what no follower saw (`--detach`, or a follower stopped). Returns
        the names recorded."""
        records = self._records()
        timings = load_json(self.timings_file) if self.timings_file.is_file() else {}
        recorded = []
        for name in sorted(done):
            ids = records.get(name, {}).get("ids")
            if not ids or timings.get(name, {}).get("slurm_job_id") == ids[-1]:
                continue
            runs = self._run_records(name, ids[-1])
            if runs and runs[-1]["exit_code"] == 0:
                self._record_timing(self.plan.jobs[name], ids[-1], runs)
                recorded.append(name)
        return recorded

    # -- status and cancel ------------------------------------------------------------------------
    def status(self) -> list[JobStatus]:
        require_slurm()
        jobs = self.plan.jobs
        if self.records_file.is_file():  # a detached grid's finished jobs into timings.json
            try:
                with root_lock(self.root):
                    self._record_finished({name for name, job in jobs.items() if job.done(self.root)})
            except GridLockedError:
                pass  # a follower is running: it records its own
        records = self._records()
        ids = {name: records[name]["ids"][-1] for name in jobs if records.get(name, {}).get("ids")}
        states = query(sorted(set(ids.values()))) if ids else {}
        rows = []
        failed: set[str] = set()
        for name, job in jobs.items():
            log = str(log_file(job, self.root))
            job_id = ids.get(name, "")
            state = states.get(job_id)
            runs = self._run_records(name, job_id) if job_id else []
            node = state.node if state is not None and state.node else (runs[-1]["node"] if runs else "")
            ran = runs[-1]["ended_at"] - runs[-1]["started_at"] if runs else None
            if job.done(self.root):
                rows.append(JobStatus(name, "done", job_id, node, ran, log))
            elif state is not None and state.live:
                wall = _elapsed_s(state.elapsed) if state.phase == "running" else None
                note = state.reason if state.phase == "queued" and state.reason not in ("", "None") else ""
                rows.append(JobStatus(name, state.phase, job_id, node, wall, log, note))
            elif job_id:
                blocked = any(d in failed for d in job.deps) or (
                    state is not None and "DependencyNeverSatisfied" in state.reason
                )
                what = "blocked" if blocked else _ended(state, runs)
                if what != "blocked":
                    failed.add(name)
                rc = runs[-1]["exit_code"] if runs else None
                rows.append(JobStatus(name, what, job_id, node, ran, log, "" if rc is None else f"exit {rc}"))
            else:
                rows.append(JobStatus(name, "not started", log=log))
        return rows

    def cancel(self) -> list[str]:
        require_slurm()
        records = self._records()
        names = [n for n in self.plan.jobs if records.get(n, {}).get("ids")]
        live, _ = self._live(records, names)
        cancel(sorted(live.values()))
        return [f"{name} (slurm job {job_id})" for name, job_id in live.items()]


def _ended(state: SlurmState | None, runs: list[dict]) -> str:
    """The state of a recorded job that is neither done nor live: failed, cancelled, timeout, ..."""
    if state is not None:
        return {"COMPLETED": "failed"}.get(state.state, state.state.lower())  # completed without its output
    return "failed" if runs else "lost (Slurm no longer knows it)"


def _elapsed_s(text: str) -> float | None:
    """squeue's %M ([days-]hours:minutes:seconds, or minutes:seconds) in seconds."""
    try:
        days, _, rest = text.rpartition("-")
        parts = [int(p) for p in rest.split(":")]
    except ValueError:
        return None
    while len(parts) < 3:
        parts.insert(0, 0)
    return (int(days or 0) * 24 + parts[0]) * 3600 + parts[1] * 60 + parts[2]


def _needs(jobs: dict[str, Job], name: str, failed: str) -> bool:
    """Whether job `name` depends on `failed`, directly or through other jobs."""
    stack, seen = list(jobs[name].deps), set()
    while stack:
        dep = stack.pop()
        if dep == failed:
            return True
        if dep not in seen and dep in jobs:
            seen.add(dep)
            stack.extend(jobs[dep].deps)
    return False


def _topological(names: list[str], jobs: dict[str, Job]) -> list[str]:
    """`names` with every job after the ones it needs (the plan's order otherwise)."""
    wanted, order, seen = set(names), [], set()

    def visit(name: str) -> None:
        if name in seen:
            return
        seen.add(name)
        for dep in jobs[name].deps:
            if dep in wanted:
                visit(dep)
        order.append(name)

    for name in names:
        visit(name)
    return order
