"""`robot-dift submit -- COMMAND`: one command as a Slurm job (through submitit), one process per task,
each with the distributed environment of `launch.slurm`; the grid's Slurm executor submits its jobs
the same way.

    robot-dift submit --gpus 8 --cpus 8 --time-min 1440 --partition gpu -- \\
        robot-dift train stage1 --preset paper --sd-source /models/sd21 --data /data/droid --out runs/s1 --resume
    robot-dift submit --nodes 2 --gpus 8 ... -- robot-dift train stage1 ... --resume     # 16 processes
    robot-dift submit --tasks-per-node 2 --wait -- robot-dift train stage2 ... --resume   # CPU, gloo

A training job with several GPUs runs one task per GPU (`--tasks-per-node` for CPU processes). The job
asks for `--signal USR2@90` and may be requeued: when Slurm signals it (its time limit is near, or it
is preempted) it requeues itself under the same job id, and the command runs again - give it a way to
continue (`robot-dift train ... --resume` continues from its last checkpoint, bit-exact). Logs:
`<folder>/<job id>_<task>_log.out|err` (submitit's) and, for the command's own output, `--log`.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from robot_dift.constants import PROG
from robot_dift.errors import UserFacingError
from robot_dift.io_utils import write_json_atomic
from robot_dift.launch.slurm import task_env

SIGNAL_DELAY_S = 90  # Slurm signals a job this long before its time limit (USR2; it requeues itself)
MAX_REQUEUES = (
    50  # time-limit requeues per job (submitit's max_num_timeout), e.g. a long Stage I in 1-day chunks
)


class SlurmMissingError(UserFacingError, RuntimeError):
    """Slurm or submitit is not installed where a Slurm executor needs them."""


class SharedRootError(UserFacingError, RuntimeError):
    """A job on a compute node could not write under the folder it was given."""


def require_slurm() -> Any:
    """submitit, with Slurm's client commands on PATH; a clear error naming what is missing otherwise."""
    try:
        import submitit  # lazy: optional dependency (the `slurm` extra)
    except ImportError:
        raise SlurmMissingError(
            "the Slurm executor needs submitit: pip install 'robot-dift[slurm]' (or pip install submitit)"
        ) from None
    missing = [c for c in ("sbatch", "squeue", "scancel", "scontrol") if shutil.which(c) is None]
    if missing:
        raise SlurmMissingError(
            f"Slurm's {', '.join(missing)} not on PATH: run on a Slurm login node (or start a local "
            "cluster: sudo bash scripts/slurm-local.sh start)"
        )
    return submitit


def _ignore_usr2() -> None:  # the command's process: the job's own handler requeues it
    signal.signal(signal.SIGUSR2, signal.SIG_IGN)


@dataclass
class TaskCommand:
    """What every task of a Slurm job runs: `command` with the distributed environment, its output
    appended to `log` (task k > 0: `<log stem>.task<k>.log`), and, from task 0, a JSON record of the
    run (`<records>/<job id>.<restart>.json`: node, start, end, exit code, peak memory). Checkpointable:
    on Slurm's signal submitit requeues it as it is; the command continues from its own checkpoints."""

    command: list[str]
    cwd: str
    log: str | None = None
    records: str | None = None
    label: str = ""
    threads: int | None = None
    env: dict[str, str] = field(default_factory=dict)

    def _log_path(self, rank: int) -> Path | None:
        if self.log is None:
            return None
        log = Path(self.log)
        return log if rank == 0 else log.with_name(f"{log.stem}.task{rank}{log.suffix}")

    def __call__(self) -> int:
        rank = int(os.environ.get("SLURM_PROCID", "0"))
        job_id = os.environ.get("SLURM_JOB_ID", "?")
        restart = int(os.environ.get("SLURM_RESTART_COUNT", "0") or 0)
        host = socket.gethostname()
        env = {**task_env(self.threads), **self.env}
        log = self._log_path(rank)
        try:
            out = None
            if log is not None:
                log.parent.mkdir(parents=True, exist_ok=True)
                out = open(log, "a")  # noqa: SIM115 - closed below
        except OSError as err:
            raise SharedRootError(
                f"{self.label or self.command[0]}: cannot write {log} on node {host} ({err}): the folder "
                "must be on a filesystem every node of the cluster shares (give --out on shared storage)"
            ) from None
        started, load0 = time.time(), os.getloadavg()[0]
        if out is not None:
            out.write(
                f"\n=== {time.strftime('%Y-%m-%d %H:%M:%S')} start {self.label} (slurm job {job_id} on {host}, "
                f"task {rank}/{env.get('WORLD_SIZE', '1')}, restart {restart})\n"
            )
            out.flush()
        proc = subprocess.Popen(
            self.command,
            cwd=self.cwd,
            env=env,
            stdout=out if out is not None else None,
            stderr=subprocess.STDOUT if out is not None else None,
            preexec_fn=_ignore_usr2,
        )
        rc = proc.wait()
        if out is not None:
            out.write(f"=== {time.strftime('%Y-%m-%d %H:%M:%S')} end {self.label}: exit {rc}\n")
            out.close()
        if rank == 0 and self.records is not None:
            import resource

            peak_kb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss  # Linux: KiB
            record = {
                "slurm_job_id": job_id,
                "restart": restart,
                "node": host,
                "started_at": started,
                "ended_at": time.time(),
                "exit_code": rc,
                "load_1min_at_start": round(load0, 2),
                "load_1min_at_end": round(os.getloadavg()[0], 2),
                "max_rss_mb": round(peak_kb / 1024, 1),
                "tasks": int(env.get("WORLD_SIZE", "1")),
                "cpu_count": os.cpu_count(),
            }
            write_json_atomic(Path(self.records) / f"{job_id}.{restart}.json", record)
        if rc != 0:
            raise RuntimeError(f"{self.label or self.command}: exit {rc}" + (f"; log {log}" if log else ""))
        return rc

    def checkpoint(self) -> Any:
        """submitit calls this on Slurm's signal: requeue the same command (it resumes from disk)."""
        import submitit  # lazy: optional dependency (the `slurm` extra)

        return submitit.helpers.DelayedSubmission(self)


def sbatch_parameters(
    *,
    name: str,
    cpus: int,
    gpus: int,
    nodes: int,
    tasks_per_node: int,
    time_min: int,
    mem_gb: float | None = None,
    partition: str | None = None,
    account: str | None = None,
    qos: str | None = None,
    constraint: str | None = None,
    extra: dict[str, Any] | None = None,
    dependency: str | None = None,
) -> dict[str, Any]:
    """submitit's SlurmExecutor parameters for one job (None values left to the cluster)."""
    params: dict[str, Any] = {
        "job_name": name,
        "cpus_per_task": cpus,
        "nodes": nodes,
        "ntasks_per_node": tasks_per_node,
        "time": time_min,
        "signal_delay_s": min(SIGNAL_DELAY_S, max(10, time_min * 60 // 4)),
        "stderr_to_stdout": True,
    }
    if gpus:
        params["gpus_per_node"] = gpus
    if mem_gb is not None:
        params["mem"] = f"{int(round(mem_gb * 1024))}M"
    for key, value in (
        ("partition", partition),
        ("account", account),
        ("qos", qos),
        ("constraint", constraint),
    ):
        if value is not None:
            params[key] = value
    additional = {"requeue": True, **(extra or {})}
    if dependency:
        additional["dependency"] = dependency
    params["additional_parameters"] = additional
    return params


def submit(folder: Path, task: TaskCommand, params: dict[str, Any]) -> str:
    """Submit `task` as a Slurm job (its submitit files in `folder`); returns the Slurm job id."""
    submitit = require_slurm()
    executor = submitit.SlurmExecutor(folder=str(folder), max_num_timeout=MAX_REQUEUES)
    executor.update_parameters(**params)
    job = executor.submit(task)
    return str(job.job_id)


# what a job asks for, by the names of `sbatch_parameters` (and of the grid's `[resources.<kind>]`)
SBATCH_FIELDS = ("cpus", "gpus", "nodes", "mem_gb", "partition", "account", "qos", "constraint", "extra")


def submit_command(
    folder: Path,
    command: list[str],
    *,
    name: str,
    cwd: str,
    log: Path,
    tasks_per_node: int,
    time_min: int,
    dependency: str | None = None,
    **resources: Any,
) -> str:
    """`command` as a Slurm job named `name`: every task runs it with the distributed environment (CPU
    threads = `cpus`), its output in `log`, the runs' records in `<folder>/records`; `resources` are
    `SBATCH_FIELDS`. Returns the Slurm job id. `robot-dift submit` and the grid's executor both
    submit this way."""
    unknown = sorted(set(resources) - set(SBATCH_FIELDS))
    if unknown:
        raise TypeError(f"submit_command: unknown resource(s) {unknown}; allowed: {', '.join(SBATCH_FIELDS)}")
    resources = {"cpus": 1, "gpus": 0, "nodes": 1, **resources}
    task = TaskCommand(
        command=command,
        cwd=cwd,
        log=str(log),
        records=str(folder / "records"),
        label=name,
        threads=resources["cpus"],
    )
    params = sbatch_parameters(
        name=name, tasks_per_node=tasks_per_node, time_min=time_min, dependency=dependency, **resources
    )
    return submit(folder, task, params)


def run_records(folder: Path, job_id: str) -> list[dict]:
    """The records a job's runs under `job_id` left in `<folder>/records` (one per restart), oldest
    first; a record being written or unreadable is left out."""
    runs = []
    for path in (folder / "records").glob(f"{job_id}.*.json"):
        try:
            runs.append(json.loads(path.read_text()))
        except (OSError, json.JSONDecodeError):
            continue
    return sorted(runs, key=lambda r: r.get("restart", 0))


# -- asking Slurm about jobs ------------------------------------------------------------------------
LIVE_STATES = {
    "PENDING": "queued",
    "REQUEUED": "queued",
    "REQUEUE_HOLD": "queued",
    "REQUEUE_FED": "queued",
    "RESV_DEL_HOLD": "queued",
    "SUSPENDED": "queued",
    "CONFIGURING": "running",
    "RUNNING": "running",
    "COMPLETING": "running",
    "RESIZING": "running",
    "SIGNALING": "running",
    "STAGE_OUT": "running",
}


@dataclass(frozen=True)
class SlurmState:
    job_id: str
    state: str  # Slurm's (PENDING, RUNNING, COMPLETED, FAILED, CANCELLED, TIMEOUT, ...)
    node: str = ""
    elapsed: str = ""
    reason: str = ""

    @property
    def live(self) -> bool:
        """Queued or running: it will still run (a dependency that can never be met does not count)."""
        return self.state in LIVE_STATES and "DependencyNeverSatisfied" not in self.reason

    @property
    def phase(self) -> str:
        return LIVE_STATES.get(self.state, self.state.lower())


def query(ids: list[str]) -> dict[str, SlurmState]:
    """What Slurm knows of these jobs: squeue (queued, running and recently ended ones), then sacct
    where accounting is on. A job Slurm has forgotten is absent from the answer."""
    if not ids:
        return {}
    wanted = set(ids)
    out: dict[str, SlurmState] = {}
    res = subprocess.run(
        ["squeue", "-h", "-t", "all", "-o", "%i|%T|%N|%M|%r", "-j", ",".join(sorted(wanted))],
        capture_output=True,
        text=True,
        check=False,
    )
    if res.returncode != 0 and len(wanted) > 1:  # one unknown id fails the whole call: ask one by one
        for job_id in wanted:
            out.update(query([job_id]))
        return out
    for line in res.stdout.splitlines():
        job_id, state, node, elapsed, reason = (line.split("|") + [""] * 5)[:5]
        if job_id in wanted:
            out[job_id] = SlurmState(job_id, state.split()[0], node, elapsed, reason)
    rest = sorted(wanted - set(out))
    if rest and shutil.which("sacct"):
        res = subprocess.run(
            ["sacct", "-n", "-P", "-X", "-o", "JobIDRaw,State,NodeList,Elapsed", "-j", ",".join(rest)],
            capture_output=True,
            text=True,
            check=False,
        )
        if res.returncode == 0:  # accounting off: an error, and the disk records decide
            for line in res.stdout.splitlines():
                job_id, state, node, elapsed = (line.split("|") + [""] * 4)[:4]
                if job_id in wanted and state:
                    out[job_id] = SlurmState(job_id, state.split()[0], node, elapsed)
    return out


def cancel(ids: list[str]) -> None:
    if ids:
        subprocess.run(["scancel", *ids], capture_output=True, text=True, check=False)


# -- robot-dift submit --------------------------------------------------------------------------------
def run(args: argparse.Namespace) -> int:
    command = list(args.command)
    if command[:1] == ["--"]:
        command = command[1:]
    if not command:
        raise ValueError("robot-dift submit: give the command after --, e.g. -- robot-dift train stage1 ...")
    if command[0] == PROG:  # the same installation as this command's
        command = [sys.executable, "-m", "robot_dift.cli", *command[1:]]
    folder = Path(args.folder).resolve()
    tasks = args.tasks_per_node or max(1, args.gpus)
    log = folder / f"{args.name}.log"
    resources = {f: getattr(args, f) for f in SBATCH_FIELDS if f != "extra"}
    job_id = submit_command(
        folder,
        command,
        name=args.name,
        cwd=os.getcwd(),
        log=log,
        tasks_per_node=tasks,
        time_min=args.time_min,
        dependency=args.dependency,
        extra=dict(_key_value(kv) for kv in args.sbatch or ()),
        **resources,
    )
    print(f"submitted slurm job {job_id}: {args.nodes} node(s) x {tasks} task(s); log {log}", flush=True)
    if not args.wait:
        return 0
    while True:
        state = query([job_id]).get(job_id)
        if state is None or not state.live:
            break
        time.sleep(args.poll_s)
    runs = run_records(folder, job_id)
    rc = runs[-1]["exit_code"] if runs else None
    final = state.state if state is not None else "unknown (Slurm forgot it; no accounting)"
    print(f"slurm job {job_id}: {final}, exit {rc}", flush=True)
    if rc != 0:
        # the command's own log, else submitit's log of the job's task 0 (its stderr, with stdout when
        # they are merged: where a job that could not even open its log, e.g. off shared storage, said why)
        theirs = [folder / f"{job_id}_0_log.{ext}" for ext in ("err", "out")]
        tails = [p for p in (log, *theirs) if p.is_file() and p.stat().st_size]
        for path in tails[:1]:
            print(f"--- the last lines of {path}:\n{path.read_text()[-2000:]}", file=sys.stderr)
        if not tails:
            print(
                f"no log to show: neither {log} nor submitit's {folder}/{job_id}_0_log.err|out was written",
                file=sys.stderr,
            )
        return 1
    return 0


def _key_value(text: str) -> tuple[str, Any]:
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise ValueError(f"--sbatch {text!r}: give OPTION=VALUE, e.g. --sbatch exclude=node13")
    return key, value


def register_cli(subparsers) -> None:
    p = subparsers.add_parser(
        "submit",
        help=__doc__.splitlines()[0],
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--name", default=PROG, help="the Slurm job name (default robot-dift)")
    p.add_argument(
        "--folder", default="runs/slurm", help="submitit's files and the log: on storage every node shares"
    )
    p.add_argument("--nodes", type=int, default=1, help="nodes (default 1)")
    p.add_argument("--gpus", type=int, default=0, help="GPUs per node; one task each (default 0)")
    p.add_argument("--tasks-per-node", type=int, help="processes per node (default: one per GPU, else 1)")
    p.add_argument("--cpus", type=int, default=1, help="CPUs per task (default 1)")
    p.add_argument("--mem-gb", type=float, help="memory per node in GB (default: the partition's)")
    p.add_argument("--time-min", type=int, default=60, help="time limit in minutes (default 60)")
    p.add_argument("--partition")
    p.add_argument("--account")
    p.add_argument("--qos")
    p.add_argument("--constraint")
    p.add_argument("--dependency", help="sbatch --dependency, e.g. afterok:1234")
    p.add_argument(
        "--sbatch", action="append", metavar="OPTION=VALUE", help="any other sbatch option (repeat)"
    )
    p.add_argument("--wait", action="store_true", help="wait for the job to end; exit 1 if it failed")
    p.add_argument("--poll-s", type=float, default=2.0, help=argparse.SUPPRESS)
    p.add_argument("command", nargs=argparse.REMAINDER, help="-- then the command each task runs")
    p.set_defaults(func=run)
