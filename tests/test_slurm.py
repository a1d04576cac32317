"""The grid and training on Slurm. Fast checks (resources, the distributed environment, the command line's
errors) run by default; the tests marked `slurm` go through a real slurmctld (sudo bash
scripts/slurm-local.sh start): a tiny grid with --detach, --status and --report whose records equal the
local executor's, a failed job whose dependents are cancelled while its siblings run, a Stage II job
cancelled with scancel that resumes bit-exact, --cancel, and 2-task gloo training through srun equal to
the 2-process accelerate run."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from robot_dift.grid.plan import GridPlan
from robot_dift.grid.resources import Resources, resource_kind
from robot_dift.grid.spec import SpecError, parse_spec
from robot_dift.launch.slurm import SlurmEnvError, distributed_env, master_port

BASE = {
    "name": "slurm-tiny",
    "seeds": [0, 1],
    "reference": "resnet",
    "tasks": {"target": ["handle-press-v3"]},
    "data": {"image_size": 32, "pretrain_episodes": 1, "target_episodes": 1},
    "budgets": {"stage2_steps": 2, "stage2_batch": 4, "ddim_steps": 2},
    "eval": {"episodes": 3, "max_steps": 16, "batch_episodes": 3},
    "arms": [
        {"name": "resnet", "encoder": "resnet18-gn", "readout": "native", "encoder_options": {"width": 16}},
        {"name": "resnet32", "encoder": "resnet18-gn", "readout": "native", "encoder_options": {"width": 32}},
    ],
}


def _spec(**changes) -> dict:
    return {**json.loads(json.dumps(BASE)), **changes}


def _toml(value) -> str:
    if isinstance(value, dict):
        return "{ " + ", ".join(f"{k} = {_toml(v)}" for k, v in value.items()) + " }"
    return json.dumps(value)


def write_spec(path: Path, spec: dict) -> Path:
    lines = [f"{k} = {_toml(v)}" for k, v in spec.items() if not isinstance(v, dict | list) or k == "seeds"]
    for section in ("tasks", "data", "budgets", "eval"):
        lines += [f"[{section}]"] + [f"{k} = {_toml(v)}" for k, v in spec.get(section, {}).items()]
    for kind, table in spec.get("resources", {}).items():
        lines += [f"[resources.{kind}]"] + [f"{k} = {_toml(v)}" for k, v in table.items()]
    for arm in spec["arms"]:
        lines += ["[[arms]]"] + [f"{k} = {_toml(v)}" for k, v in arm.items()]
    path.write_text("\n".join(lines) + "\n")
    return path


# -- fast: no Slurm needed ---------------------------------------------------------------------------
def test_resources_parse_fail_by_name_and_never_enter_job_names(tmp_path):
    spec = parse_spec(
        _spec(resources={"stage2": {"gpus": 2, "partition": "gpu", "extra": {"exclude": "n3"}}})
    )
    assert spec.resources["stage2"] == Resources(gpus=2, partition="gpu", extra={"exclude": "n3"})
    assert spec.resources["stage2"].tasks("stage2") == 2 and Resources(gpus=2).tasks("eval") == 1
    plain = GridPlan(parse_spec(_spec()), tmp_path)
    assert list(GridPlan(spec, tmp_path).jobs) == list(plain.jobs)  # where a job runs is not what it is
    cases = [
        ({"stage2": {"gpu": 2}}, r"resources.stage2: unknown field 'gpu' \(did you mean 'gpus'\?\)"),
        ({"stage3": {"gpus": 1}}, r"resources: unknown field 'stage3'"),
        ({"eval": {"cpus": 0}}, r"resources.eval: cpus=0 must be an integer >= 1"),
        ({"eval": {"mem_gb": "lots"}}, r"resources.eval: mem_gb='lots' must be a positive number"),
        ({"eval": {"extra": {"exclude": [1]}}}, r"extra.exclude=\[1\] must be a string"),
        ({"eval": 3}, r"resources.eval: 3 must be a table"),
    ]
    for resources, match in cases:
        with pytest.raises(SpecError, match=match):
            parse_spec(_spec(resources=resources))
    kinds = {resource_kind(j.kind, j.params) for j in plain.jobs.values()}
    assert kinds == {"demos", "stage2", "eval"}


def test_shipped_specs_ask_for_what_their_jobs_use():
    from robot_dift.grid.spec import load_spec

    for name in ("table1", "table2", "table2b"):  # the paper's Stage I: 8 GPUs on one node
        res = load_spec(name).resources["stage1"]
        assert (res.gpus, res.nodes, res.tasks("stage1")) == (8, 1, 8), name
    for name in ("cpu-pilot", "cpu-table1", "cpu-table2"):  # one core a job, two for the demos
        res = load_spec(name).resources
        assert res["demos"].cpus == 2 and all(r.gpus == 0 for r in res.values()), name
        assert {k: r.cpus for k, r in res.items() if k != "demos"} == dict.fromkeys(
            ("teacher", "dino", "latent", "stage1", "stage2", "finetune", "eval"), 1
        )


SLURM_ENV = {
    "SLURM_NTASKS": "4",
    "SLURM_PROCID": "3",
    "SLURM_LOCALID": "1",
    "SLURM_NODEID": "1",
    "SLURM_JOB_NUM_NODES": "2",
    "SLURM_JOB_NODELIST": "gpu7",
    "SLURM_JOB_ID": "123456",
}


def test_distributed_env_from_slurm_variables():
    env = distributed_env(SLURM_ENV)
    assert env == {
        "RANK": "3",
        "WORLD_SIZE": "4",
        "LOCAL_RANK": "1",
        "LOCAL_WORLD_SIZE": "2",
        "NODE_RANK": "1",
        "GROUP_RANK": "1",
        "MASTER_ADDR": "gpu7",
        "MASTER_PORT": str(20000 + 123456 % 20000),
    }
    assert master_port(123456) != master_port(123457)  # two jobs on one node: two ports
    assert distributed_env({**SLURM_ENV, "SLURM_NTASKS": "1"}) == {}  # one task: the command as it is
    with pytest.raises(SlurmEnvError, match="SLURM_NTASKS=3 over 2 nodes"):
        distributed_env({**SLURM_ENV, "SLURM_NTASKS": "3"})
    with pytest.raises(SlurmEnvError, match="SLURM_PROCID is not set"):
        distributed_env({k: v for k, v in SLURM_ENV.items() if k != "SLURM_PROCID"})


def test_sbatch_parameters_and_the_command_line_errors(tmp_path, monkeypatch):
    from robot_dift.cli import main
    from robot_dift.launch.submit import SlurmMissingError, require_slurm, sbatch_parameters

    p = sbatch_parameters(
        name="j", cpus=2, gpus=8, nodes=1, tasks_per_node=8, time_min=60, mem_gb=1.5, dependency="afterok:7:8"
    )
    assert p["gpus_per_node"] == 8 and p["ntasks_per_node"] == 8 and p["mem"] == "1536M"
    assert p["additional_parameters"] == {"requeue": True, "dependency": "afterok:7:8"}
    spec = write_spec(tmp_path / "s.toml", _spec())
    assert main(["grid", "--spec", str(spec), "--out", str(tmp_path), "--detach"]) == 2
    assert main(["grid", "--spec", str(spec), "--out", str(tmp_path), "--slurm-partition", "gpu"]) == 2
    assert main(["grid", "--spec", str(spec), "--out", str(tmp_path), "--cancel"]) == 2  # local: no cancel
    monkeypatch.setitem(sys.modules, "submitit", None)  # not installed
    with pytest.raises(SlurmMissingError, match=r"pip install 'robot-dift\[slurm\]'"):
        require_slurm()


def test_a_signalled_job_requeues_the_same_command(tmp_path):
    """On Slurm's signal (time limit near, preemption) submitit requeues what `checkpoint` returns: the
    same command, which continues from its own checkpoints on disk."""
    from robot_dift.launch.submit import TaskCommand

    task = TaskCommand(command=["true"], cwd=str(tmp_path), log=str(tmp_path / "x.log"), label="x")
    again = task.checkpoint()
    assert again.function is task and again.args == () and again.kwargs == {}
    rank1 = task._log_path(1)
    assert rank1 == tmp_path / "x.task1.log" and task._log_path(0) == tmp_path / "x.log"


def test_a_job_that_cannot_write_its_log_says_the_root_must_be_shared(tmp_path, monkeypatch):
    """A task whose log cannot be opened on its node (here: the path is a folder) fails naming the log,
    the node, and that the folder must be on storage every node shares; the command never starts."""
    from robot_dift.launch.submit import SharedRootError, TaskCommand

    monkeypatch.setenv("SLURM_NTASKS", "1")  # as in a one-task Slurm job
    log = tmp_path / "job.log"
    log.mkdir()
    marker = tmp_path / "ran"
    task = TaskCommand(command=["touch", str(marker)], cwd=str(tmp_path), log=str(log), label="eval/x")
    with pytest.raises(SharedRootError, match=r"eval/x: cannot write .*job\.log on node .*every node of the"):
        task()
    assert not marker.exists()


def test_local_status_lists_every_job(tmp_path, capsys):
    from robot_dift.cli import main

    spec = write_spec(tmp_path / "s.toml", _spec())
    assert main(["grid", "--spec", str(spec), "--out", str(tmp_path / "root"), "--status"]) == 0
    out = capsys.readouterr().out
    assert "9 jobs in" in out and "9 not started" in out and "demos/target-" in out


# -- through a real slurmctld -------------------------------------------------------------------------
def _slurm_up() -> None:
    missing = [c for c in ("sbatch", "squeue", "sinfo") if shutil.which(c) is None]
    if missing:
        pytest.fail(
            f"{missing} not on PATH: start the local cluster (sudo bash scripts/slurm-local.sh start)"
        )
    res = subprocess.run(["sinfo", "-h", "-o", "%T"], capture_output=True, text=True)
    if res.returncode != 0 or not any(s.startswith(("idle", "mixed", "alloc")) for s in res.stdout.split()):
        pytest.fail(
            f"no Slurm node up ({res.stdout.strip()} {res.stderr.strip()}): scripts/slurm-local.sh start"
        )


def _grid(*args, check: int | None = 0) -> subprocess.CompletedProcess:
    """`robot-dift grid ...` as its own process (a user's command; the follower polls every 5 s)."""
    cmd = [sys.executable, "-m", "robot_dift.cli", "grid", *args]
    res = subprocess.run(
        cmd, capture_output=True, text=True, timeout=3600
    )  # a guard: minutes on an idle machine
    if check is not None:
        assert res.returncode == check, res.stdout[-3000:] + res.stderr[-3000:]
    return res


def _squeue_names() -> list[str]:
    res = subprocess.run(["squeue", "-h", "-o", "%j"], capture_output=True, text=True, check=True)
    return res.stdout.split()


def _records(root: Path) -> dict[str, dict]:
    return json.loads((root / "slurm" / "jobs.json").read_text())


def _wait(predicate, timeout_s: float, what: str, poll_s: float = 1.0):
    t0 = time.time()
    while time.time() - t0 < timeout_s:
        value = predicate()
        if value:
            return value
        time.sleep(poll_s)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


# Submitted with `--slurm-extra begin=now+3600`: Slurm holds every job (reason BeginTime) until the test
# starts it (`_start_now`). A `robot-dift grid` process takes 12 s of CPU (minutes of wall at nice 19
# beside other work), the tiny jobs 5-15 s each: without the hold, the jobs a re-run or --cancel is
# meant to find queued may all have ended before it asks Slurm (2026-12-22: the re-run found 9 done).
HELD = ("--slurm-extra", "begin=now+3600")


def _start_now(ids) -> None:
    """Let held jobs start (their dependencies still apply)."""
    for job_id in ids:
        subprocess.run(
            ["scontrol", "update", f"jobid={job_id}", "StartTime=now"], check=True, capture_output=True
        )


def _cancel_on_error(ids):
    """A context that scancels `ids` if the block fails, so held jobs do not outlive a failed test."""
    import contextlib

    @contextlib.contextmanager
    def guard():
        try:
            yield
        except BaseException:
            subprocess.run(["scancel", *ids()], capture_output=True, check=False)
            raise

    return guard()


@pytest.fixture(scope="module")
def tiny_roots(tmp_path_factory):
    """The tiny spec (2 arms x 1 task x 2 seeds x 3 episodes) run by the local executor, then submitted
    to Slurm with --detach, held (HELD), submitted with --detach again while all 9 jobs are queued, seen
    with --status while they are, then started and seen once more with --status at the end. In between it
    waits on squeue, not on --status: each `robot-dift grid` is a process that imports the planner's stack
    (about 12 s of CPU here), which polling would take from the jobs on a 2-CPU node."""
    _slurm_up()
    base = tmp_path_factory.mktemp("slurm_grid")
    spec = write_spec(base / "tiny.toml", _spec())
    local, slurm = base / "local", base / "slurm"
    t0 = time.perf_counter()
    _grid("--spec", str(spec), "--out", str(local))
    local_s = time.perf_counter() - t0
    grid = ("--spec", str(spec), "--out", str(slurm), "--executor", "slurm", "--detach", *HELD)
    first = _grid(*grid)
    assert "submitted 9 job(s)" in first.stdout, first.stdout
    ids = {name: r["ids"] for name, r in _records(slurm).items()}
    latest = {i[-1] for i in ids.values()}
    with _cancel_on_error(lambda: sorted(latest)):
        queued = _squeue_names()
        assert len(queued) == 9 and {_squeue_state(i) for i in latest} == {"PENDING"}, queued
        again = _grid(*grid)
        assert {name: r["ids"] for name, r in _records(slurm).items()} == ids  # nothing submitted twice
        after = _squeue_names()
        assert sorted(after) == sorted(queued)  # each job queued once, by squeue
        assert "submitted 0 job(s)" in again.stdout, again.stdout
        assert "9 already queued or running (not submitted again)" in again.stdout, again.stdout
        on_the_way = _grid("--spec", str(spec), "--out", str(slurm), "--status").stdout
        t0 = time.perf_counter()
        _start_now(latest)
        _wait(
            lambda: not latest & set(_squeue_ids()), 3600, "the detached grid's jobs to leave the queue", 2.0
        )
        slurm_s = time.perf_counter() - t0
    status = _grid("--spec", str(spec), "--out", str(slurm), "--status").stdout
    assert "9 done" in status.splitlines()[-1], status
    return {
        "spec": spec,
        "local": local,
        "slurm": slurm,
        "on_the_way": on_the_way,
        "status": status,
        "local_s": local_s,
        "slurm_s": slurm_s,
        "ids": ids,
    }


@pytest.mark.slurm
@pytest.mark.xdist_group(name="slurm")  # one worker: one cluster, one shared grid root
def test_tiny_grid_on_slurm_equals_the_local_executor(tiny_roots):
    from robot_dift.grid.runner import episode_records

    local, slurm = tiny_roots["local"], tiny_roots["slurm"]
    on_the_way = [line.split()[1] for line in tiny_roots["on_the_way"].splitlines()[1:-1]]
    assert on_the_way == ["queued"] * 9, tiny_roots["on_the_way"]  # --status while held
    assert "BeginTime" in tiny_roots["on_the_way"], tiny_roots["on_the_way"]  # with Slurm's reason
    for line in tiny_roots["status"].splitlines()[1:-1]:  # every job: done, its Slurm id, node, log
        name, state, job_id, node, _, log = line.split()
        assert state == "done" and tiny_roots["ids"][name][-1] == job_id and node and Path(log).is_file()
    report = _grid("--spec", str(tiny_roots["spec"]), "--out", str(slurm), "--report").stdout
    assert "Table 1 layout" in report and "not complete" not in report
    cells = episode_records(slurm)
    assert len(cells) == 4 and cells == episode_records(local)  # record for record
    timings = {n: json.loads((root / "timings.json").read_text()) for n, root in (("l", local), ("s", slurm))}
    for name, t in timings["s"].items():
        assert t["executor"] == "slurm" and t["slurm_job_id"] == tiny_roots["ids"][name][-1]
        if "weights_sha256" in timings["l"][name]:  # the trained policies, bit for bit
            assert t["weights_sha256"] == timings["l"][name]["weights_sha256"], name
        log = (slurm / "logs" / f"{name.replace('/', '__')}.log").read_text()
        assert f"(slurm job {t['slurm_job_id']} on {t['node']}" in log, name
    print(
        f"tiny grid: local {tiny_roots['local_s']:.0f} s, slurm {tiny_roots['slurm_s']:.0f} s; "
        f"submitted to start: {[t['submitted_to_start_s'] for t in timings['s'].values()]}"
    )


def _corrupt_checkpoint(out: Path) -> None:
    """A checkpoint whose state is not JSON: the job's resume fails, as a real corrupt file would."""
    from robot_dift.train.runner import CHECKPOINTS, STATE_FILE

    ckpt = out / CHECKPOINTS / "step_00000001"
    ckpt.mkdir(parents=True)
    (ckpt / STATE_FILE).write_text("not json")


@pytest.mark.slurm
@pytest.mark.xdist_group(name="slurm")  # one worker: one cluster, one shared grid root
def test_a_failed_job_is_reported_its_dependents_cancelled_its_siblings_run(tiny_roots):
    slurm = tiny_roots["slurm"]
    spec = write_spec(slurm.parent / "seed2.toml", _spec(name="slurm-seed2", seeds=[2]))
    plan = GridPlan(parse_spec(_spec(name="slurm-seed2", seeds=[2])), slurm)
    broken = next(j for j in plan.jobs.values() if j.kind == "train" and j.name.startswith("train/resnet32-"))
    _corrupt_checkpoint(broken.out(slurm))
    res = _grid("--spec", str(spec), "--out", str(slurm), "--executor", "slurm", check=1)
    out = res.stdout
    assert f"FAILED {broken.name}" in out and "JSONDecodeError" in out  # the log's tail
    dependents = [j for j in plan.jobs.values() if broken.name in j.deps]
    assert len(dependents) == 1 and f"cancelled 1 job(s) that need {broken.name}" in out
    assert not any(j.done(slurm) for j in dependents)
    siblings = [j for j in plan.jobs.values() if j.name not in {broken.name, *(d.name for d in dependents)}]
    assert all(j.done(slurm) for j in siblings)  # the other arm trained and was evaluated
    status = _grid("--spec", str(spec), "--out", str(slurm), "--status").stdout
    rows = {line.split()[0]: line for line in status.splitlines()[1:-1]}
    assert " failed " in rows[broken.name] and "exit 1" in rows[broken.name]
    assert all(" cancelled " in rows[d.name] or " blocked " in rows[d.name] for d in dependents)


@pytest.mark.slurm
@pytest.mark.xdist_group(name="slurm")  # one worker: one cluster, one shared grid root
def test_a_requeued_stage2_job_resumes_by_itself_and_a_cancelled_one_on_rerun_bit_exact(tmp_path):
    from robot_dift.grid.runner import weights_sha256

    _slurm_up()
    slurm = tmp_path / "root"
    data = _spec(name="slurm-resume", seeds=[3], arms=BASE["arms"][:1])
    data["budgets"] = {
        **data["budgets"],
        "stage2_steps": 500,
    }  # checkpoints at 250 (the grid's save_every), 500
    spec = write_spec(tmp_path / "resume.toml", data)
    plan = GridPlan(parse_spec(data), slurm)
    train = next(j for j in plan.jobs.values() if j.kind == "train")
    demos = next(j for j in plan.jobs.values() if j.kind == "demos")
    log = slurm / "logs" / f"{train.name.replace('/', '__')}.log"
    _grid("--spec", str(spec), "--out", str(slurm), "--executor", "slurm", "--detach")
    job_id = _records(slurm)[train.name]["ids"][-1]
    _wait(lambda: demos.done(slurm), 1800, "the demonstrations")
    # the same job uninterrupted, outside the grid and Slurm, on the other core meanwhile
    job = json.loads((slurm / "jobs" / f"{train.name.replace('/', '__')}.json").read_text())
    job["out"] = str(tmp_path / "uninterrupted")
    (tmp_path / "job.json").write_text(json.dumps(job))
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "robot_dift.grid.jobs", str(tmp_path / "job.json")]
    reference = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    step250 = train.out(slurm) / "checkpoints" / "step_00000250"
    _wait(step250.is_dir, 1800, "the step-250 checkpoint")
    # preempted: Slurm requeues it (same id) and it continues from its checkpoint by itself
    subprocess.run(["scontrol", "requeue", job_id], check=True, capture_output=True)
    _wait(lambda: _squeue_state(job_id) == "PENDING", 120, "the requeued job to be queued")
    # Slurm holds a requeued job about 2 min (BeginTime) before it may start again: not the test's point
    subprocess.run(
        ["scontrol", "update", f"jobid={job_id}", "StartTime=now"], check=True, capture_output=True
    )
    _wait(lambda: "resumed from" in log.read_text(), 600, "the requeued job to resume")
    text = log.read_text()
    assert f"(slurm job {job_id} on " in text and "restart 1)" in text and "at step 250" in text
    assert _records(slurm)[train.name]["ids"] == [job_id]  # nothing submitted again
    # cancelled: the re-run submits it again and it continues from its checkpoint
    subprocess.run(["scancel", job_id], check=True)
    _wait(lambda: job_id not in _squeue_ids(), 120, "the cancel")
    assert not train.done(slurm)
    status = _grid("--spec", str(spec), "--out", str(slurm), "--status").stdout
    assert " cancelled " in next(line for line in status.splitlines() if line.startswith(train.name))
    _grid("--spec", str(spec), "--out", str(slurm), "--executor", "slurm")  # the re-run resumes it
    ids = _records(slurm)[train.name]["ids"]
    assert len(ids) == 2 and ids[0] == job_id
    text = log.read_text()
    assert f"(slurm job {ids[1]} on " in text and text.count("resumed from") == 2
    _, err = reference.communicate(timeout=3600)
    assert reference.returncode == 0, err[-3000:]
    got = weights_sha256(train.out(slurm) / "policy")
    assert weights_sha256(tmp_path / "uninterrupted" / "policy") == got  # bit for bit


def _squeue_state(job_id: str) -> str:
    res = subprocess.run(["squeue", "-h", "-j", job_id, "-o", "%T"], capture_output=True, text=True)
    return res.stdout.strip()


def _squeue_ids() -> list[str]:
    return subprocess.run(
        ["squeue", "-h", "-o", "%i"], capture_output=True, text=True, check=True
    ).stdout.split()


@pytest.mark.slurm
@pytest.mark.xdist_group(name="slurm")  # one worker: one cluster, one shared grid root
def test_cancel_stops_the_grids_queued_and_running_jobs(tmp_path):
    """--cancel while the two trainings run (5000 steps: minutes, far longer than the --cancel process)
    and their evaluations wait on them: all four cancelled, and --status shows them so."""
    _slurm_up()
    slurm = tmp_path / "root"
    data = _spec(name="slurm-cancel", seeds=[4])
    data["budgets"] = {**data["budgets"], "stage2_steps": 5000}
    spec = write_spec(tmp_path / "cancel.toml", data)
    first = _grid("--spec", str(spec), "--out", str(slurm), "--executor", "slurm", "--detach").stdout
    assert "submitted 5 job(s)" in first  # the demos, two trainings, two evaluations
    records = _records(slurm)
    ids = [r["ids"][-1] for r in records.values()]
    trains = {n: r["ids"][-1] for n, r in records.items() if n.startswith("train/")}
    evals = [n for n in records if n.startswith("eval/")]
    assert len(trains) == 2 and len(evals) == 2, list(records)
    with _cancel_on_error(lambda: ids):
        _wait(
            lambda: {_squeue_state(i) for i in trains.values()} == {"RUNNING"}, 600, "both trainings to run"
        )
        out = _grid("--spec", str(spec), "--out", str(slurm), "--cancel").stdout
    assert "cancelled 4 job(s)" in out and all(f"{n} (slurm job" in out for n in [*trains, *evals]), out
    _wait(lambda: not set(ids) & set(_squeue_ids()), 60, "the jobs to leave the queue")
    status = _grid("--spec", str(spec), "--out", str(slurm), "--status").stdout
    rows = {line.split()[0]: line for line in status.splitlines()[1:-1]}
    assert len(rows) == 5 and " done " in next(r for n, r in rows.items() if n.startswith("demos/")), status
    assert all(" cancelled " in rows[n] for n in trains), status  # were running
    assert all(" cancelled " in rows[n] or " blocked " in rows[n] for n in evals), status  # were queued
    for name in trains:  # stopped mid-run: started under its id, never ended well
        log = (slurm / "logs" / f"{name.replace('/', '__')}.log").read_text()
        assert f"(slurm job {trains[name]} on " in log and f"end {name}: exit 0" not in log, log[-2000:]


@pytest.mark.slurm
@pytest.mark.xdist_group(name="slurm")  # one worker: one cluster, one shared grid root
def test_two_task_gloo_training_through_srun_equals_two_process_accelerate(tmp_path):
    """`robot-dift submit --tasks-per-node 2`: 2 Slurm tasks, each with the distributed environment from
    Slurm's, against `accelerate launch --multi_gpu --num_processes 2` (tests/test_train.py's run)."""
    import numpy as np
    import torch
    from safetensors.torch import load_file

    from robot_dift.data.base import Episode
    from robot_dift.data.hdf5 import write_robomimic_hdf5

    _slurm_up()
    rng = np.random.default_rng(0)
    episodes = [
        Episode(
            actions=rng.uniform(-1, 1, (18 + i, 4)).astype(np.float32),
            images={
                c: rng.integers(0, 256, (18 + i, 32, 32, 3), dtype=np.uint8) for c in ("corner", "wrist")
            },
            instruction="press the button",
            state=rng.normal(size=(18 + i, 4)).astype(np.float32),
        )
        for i in range(3)
    ]
    demos = tmp_path / "demos.hdf5"
    write_robomimic_hdf5(
        demos,
        episodes,
        env_args={"env_name": "synthetic", "type": "test", "env_kwargs": {"cameras": ["corner", "wrist"]}},
    )
    train = ["train", "stage2", "--encoder", "resnet18-gn", "--encoder-opt", "width=16", "--readout", "native",
             "--data", str(demos), "--steps", "2", "--batch-size", "4", "--save-every", "1", "--tracker", "none",
             "--quiet"]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    accelerate = [sys.executable, "-m", "accelerate.commands.launch", "--multi_gpu", "--num_processes", "2",
                  "--num_machines", "1", "--mixed_precision", "no", "--dynamo_backend", "no", "-m", "robot_dift.cli"]  # fmt: skip
    res = subprocess.run(
        [*accelerate, *train, "--out", str(tmp_path / "acc")], capture_output=True, text=True, env=env
    )
    assert res.returncode == 0, res.stderr[-3000:]
    submit = [sys.executable, "-m", "robot_dift.cli", "submit", "--folder", str(tmp_path / "slurm"), "--name", "gloo",
              "--tasks-per-node", "2", "--time-min", "10", "--wait", "--poll-s", "1", "--", "robot-dift", *train,
              "--out", str(tmp_path / "srun")]  # fmt: skip
    res = subprocess.run(submit, capture_output=True, text=True, env=env, timeout=900)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    log = (tmp_path / "slurm" / "gloo.log").read_text()
    assert "task 0/2" in log and (tmp_path / "slurm" / "gloo.task1.log").is_file()
    summary = json.loads((tmp_path / "srun" / "train_summary.json").read_text())
    assert summary["num_processes"] == 2
    last = lambda out: sorted((out / "checkpoints").glob("step_*"))[-1] / "model.safetensors"  # noqa: E731
    a, b = load_file(str(last(tmp_path / "acc"))), load_file(str(last(tmp_path / "srun")))
    assert set(a) == set(b) and all(
        torch.equal(a[k], b[k]) for k in a
    )  # the same 2-rank gloo run, bit for bit


@pytest.mark.slurm
def test_submit_wait_shows_why_a_job_failed(tmp_path):
    """`robot-dift submit --wait` of a failing command ends 1 with the tail of the command's own log; of a
    job that could not even open its log (its path is a folder here, as a path off shared storage would
    be on the node), with the tail of submitit's stderr, where the job's reason is."""
    _slurm_up()
    folder = tmp_path / "slurm"
    base = [sys.executable, "-m", "robot_dift.cli", "submit", "--folder", str(folder), "--time-min", "5",
            "--wait", "--poll-s", "1"]  # fmt: skip
    failing = [sys.executable, "-c", "print('the reason: boom', flush=True); raise SystemExit(3)"]
    res = subprocess.run(
        [*base, "--name", "boom", "--", *failing], capture_output=True, text=True, timeout=600
    )
    assert res.returncode == 1, res.stdout + res.stderr
    assert "the reason: boom" in res.stderr and "boom.log" in res.stderr
    (folder / "blocked.log").mkdir(parents=True)
    res = subprocess.run(
        [*base, "--name", "blocked", "--", sys.executable, "-c", "pass"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert res.returncode == 1, res.stdout + res.stderr
    assert "_0_log." in res.stderr and "every node of the cluster shares" in res.stderr, res.stderr[-2000:]
