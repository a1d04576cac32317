"""Closed-loop evaluation of any `VisuomotorPolicy` on a task suite: batched, resumable, parallel, sharded.

    robot-dift eval --policy runs/policy --suite mw-24 --episodes 50 --workers 2 --out runs/eval
    robot-dift eval --policy scripted-expert --suite mw-cpu --episodes 10 --out runs/expert

Each worker loads the policy once on the deployed path (`prepare_for_inference`: eval mode, SDPA,
cast once to `dtype`) and runs `batch_episodes` episodes at a time, planning for all of them in one
policy call (robot_dift.eval.episodes). Episodes use the simulator's held-out *evaluation* layouts
(`robot_dift.sim.layouts`), never a layout a demonstration was recorded in; an episode's result
does not depend on its batch (each draws its own sampling noise).

Outputs in `--out DIR`:
    episodes.jsonl   one record per finished episode, appended with flush + fsync; a re-run with
                     the same settings skips every (task, episode) already recorded
    results.json     per-task, per-category, average and contact-sensitive average success
    results.md       the same in the layout of the paper's Table 1, then per task
    videos/          with --video: MP4 per episode, views side by side
    eval_config.json the settings a resume must match

Parallelism: `workers` processes (spawn), each loading the policy once through the picklable
`policy_factory`, each taking chunks of whole batches (`chunk_size`: at most 4 batches, and at
least two chunks per worker). On several GPUs launch under
accelerate (or torchrun; on CPU-only machines torchrun forms a gloo group), e.g.

    accelerate launch --num_processes 8 -m robot_dift.cli eval --policy runs/policy --suite mw-24 --out runs/eval
    torchrun --nproc_per_node 2 -m robot_dift.cli eval --policy scripted-expert --suite mw-cpu --out runs/eval

each rank takes episodes i with i % world_size == rank (of the full task x episode list), puts the
policy on its device, appends to `episodes.rank<r>.jsonl`; after a barrier rank 0 merges the
records into `episodes.jsonl` and writes the results.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import ClassVar

from tqdm import tqdm

from robot_dift.constants import PRECISIONS
from robot_dift.eval.episodes import EpisodeSettings, policy_observes, run_episodes
from robot_dift.eval.records import RECORDS, RecordWriter, check_config, read_records
from robot_dift.eval.report import summarize
from robot_dift.eval.report_libero import check_libero_episodes, results_markdown_for
from robot_dift.eval.video import write_mp4
from robot_dift.io_utils import write_json_atomic, write_text_atomic
from robot_dift.policy.interface import EvalPreparable, VisuomotorPolicy
from robot_dift.sim import _workers
from robot_dift.sim.base import EnvConfig
from robot_dift.sim.registry import check_available, make_env
from robot_dift.sim.suites import backend_of

POLICY_INFO = "policy.json"
RESULTS_JSON = "results.json"
RESULTS_MD = "results.md"
# episode length caps when --max-steps is not given (MetaWorld: the demos' cap; LIBERO-10 and
# RoboCasa: their usual evaluation horizons)
DEFAULT_MAX_STEPS = {"metaworld": 300, "libero": 520, "robocasa": 500}
EXPERT_POLICY = "scripted-expert"
DTYPES = PRECISIONS

PolicyFactory = Callable[[], object]


@dataclass(frozen=True)
class EvalConfig:
    """Settings of one evaluation. `FINGERPRINT` fields must match for a resume."""

    FINGERPRINT: ClassVar[tuple[str, ...]] = (
        "seed",
        "image_size",
        "max_steps",
        "n_action_steps",
        "policy_name",
    )

    tasks: tuple[str, ...]
    out_dir: str
    episodes: int = 50
    seed: int = 0
    workers: int = 1
    batch_episodes: int = 8  # episodes a worker runs at once, planned in one policy call
    dtype: str = "auto"  # the deployed path's precision (cast once); auto: fp32 (EVAL_PREFERS)
    render: str = "needed"  # "needed": only frames a plan reads; "all": every frame (the unoptimised path)
    image_size: int | None = None  # render size; None: the policy's image_size
    max_steps: int | None = None  # None: DEFAULT_MAX_STEPS of the task's simulator
    n_action_steps: int | None = None  # actions executed per chunk; None: the policy's Ta
    video: bool = False
    video_episodes: int | None = None  # with video: record episodes < this per task; None: all
    policy_name: str = "policy"
    device: str | None = None  # move the policy there (nn.Module.to); None: leave it as loaded
    fps: int = 20

    def __post_init__(self) -> None:
        object.__setattr__(self, "tasks", tuple(self.tasks))
        if not self.tasks:
            raise ValueError("no tasks to evaluate")
        for name in ("episodes", "workers", "batch_episodes"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {name}={getattr(self, name)}")
        for name in ("image_size", "max_steps", "n_action_steps", "video_episodes"):
            value = getattr(self, name)
            if value is not None and value < 1:
                raise ValueError(f"{name} must be >= 1 (or None), got {value}")
        if self.seed < 0:
            raise ValueError(f"seed must be >= 0, got {self.seed=}")
        if self.dtype not in DTYPES:
            raise ValueError(f"dtype={self.dtype!r}; allowed: {', '.join(DTYPES)}")
        if self.render not in ("needed", "all"):
            raise ValueError(f"render={self.render!r}; allowed: 'needed', 'all'")

    def max_steps_for(self, task: str) -> int:
        return self.max_steps if self.max_steps is not None else DEFAULT_MAX_STEPS[backend_of(task)]

    def wants_video(self, task: str, episode: int) -> bool:
        return self.video and (self.video_episodes is None or episode < self.video_episodes)


# ---------------------------------------------------------------------------- worker side
_WORKER: dict = {}
_PROTOCOL_MEMBERS = (
    "n_obs_steps",
    "horizon",
    "n_action_steps",
    "action_dim",
    "camera_names",
    "image_size",
    "use_state",
    "reset",
    "predict_action_chunk",
    "predict_trajectory",
)


def load_policy_checked(policy_factory: PolicyFactory, device: str | None, dtype: str = "auto"):
    """Call the factory once, move the policy to `device`, check the protocol, ready the deployed path."""
    policy = policy_factory()
    if not isinstance(policy, VisuomotorPolicy):
        missing = [a for a in _PROTOCOL_MEMBERS if not hasattr(policy, a)]
        raise TypeError(f"{type(policy).__name__} does not implement VisuomotorPolicy (missing: {missing})")
    if device is not None and hasattr(policy, "to"):
        policy = policy.to(device)
    if isinstance(policy, EvalPreparable):  # e.g. a RobotDiftPolicy: cast once, SDPA, eval, no grad
        policy.prepare_for_eval(dtype)
    elif hasattr(policy, "eval"):
        policy.eval()
    return policy


def policy_info(policy) -> dict:
    return {
        "type": type(policy).__name__,
        "name": str(getattr(policy, "name", type(policy).__name__)),
        "n_obs_steps": int(policy.n_obs_steps),
        "horizon": int(policy.horizon),
        "n_action_steps": int(policy.n_action_steps),
        "action_dim": int(policy.action_dim),
        "camera_names": list(policy.camera_names),
        "image_size": int(policy.image_size),
        "use_state": bool(policy.use_state),
    }


def chunk_size(n_jobs: int, workers: int, batch: int) -> int:
    """Jobs handed to a worker at a time: whole batches (at most 4), yet at least two chunks per worker.

    Jobs are task-major, and one task can take far longer than another (every episode failing runs
    to `max_steps`): chunks of a whole task would leave a worker idle while another runs that task
    alone. Episode results do not depend on the chunking (each episode seeds its own noise)."""
    per_worker = max(1, math.ceil(n_jobs / (2 * max(1, workers))))
    if per_worker < batch:
        return per_worker
    return batch * min(4, per_worker // batch)


def _worker_init(policy_factory: PolicyFactory, device: str | None, threads: int, dtype: str) -> None:
    _workers.limit_threads(threads)
    import torch  # lazy: heavy dependency (torch)

    torch.set_num_threads(threads)
    _WORKER.clear()
    try:
        _WORKER["policy"] = load_policy_checked(policy_factory, device, dtype)
    except Exception as err:  # raised again by the first job, so the caller sees it (not a broken pool)
        _WORKER["init_error"] = err
    _WORKER["envs"] = {}


def _worker_env(task: str, slot: int, config: EvalConfig):
    """The worker's environment for (task, slot): one instance per concurrently running episode."""

    envs = _WORKER["envs"]
    if (task, slot) not in envs:
        policy = _WORKER["policy"]
        envs[(task, slot)] = make_env(
            EnvConfig(
                task,
                cameras=tuple(policy.camera_names),
                image_size=config.image_size or int(policy.image_size),
                split="eval",
                seed=config.seed,
                max_steps=config.max_steps_for(task),
                # a policy that reads no frames (oracle-state) gets none rendered, unless a video wants them
                render_images=policy_observes(policy)[0] or config.video,
            )
        )
    return envs[(task, slot)]


def run_jobs(jobs: Sequence[tuple[str, int]], config: EvalConfig) -> list[tuple[dict, dict]]:
    """Run (task, episode) jobs in this worker, batched; writes their videos; returns (record, policy info)."""
    return list(iter_jobs(jobs, config))


def iter_jobs(jobs: Sequence[tuple[str, int]], config: EvalConfig) -> Iterator[tuple[dict, dict]]:
    """`run_jobs`, yielding each (record, policy info) as its episode ends."""

    if "init_error" in _WORKER:
        raise _WORKER["init_error"]
    policy = _WORKER["policy"]
    settings = EpisodeSettings(
        config.seed, config.max_steps_for, config.n_action_steps, config.render == "all"
    )
    for record, frames in run_episodes(
        policy,
        jobs,
        settings,
        lambda task, slot: _worker_env(task, slot, config),
        batch=config.batch_episodes,
        video=config.wants_video,
    ):
        if frames:
            outcome = "success" if record["success"] else "failure"
            rel = Path("videos") / record["task"] / f"episode_{record['episode']:03d}_{outcome}.mp4"
            write_mp4(frames, Path(config.out_dir) / rel, fps=config.fps)
            record["video"] = str(rel)
        yield record, policy_info(policy)


def _close_worker() -> None:
    for env in _WORKER.get("envs", {}).values():
        env.close()
    _WORKER.clear()


# ---------------------------------------------------------------------------- distribution
def _distributed():
    """(rank, world size, device, barrier) under `accelerate launch`; (0, 1, None, no-op) otherwise."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1, None, lambda: None
    import torch  # lazy: heavy dependency (torch)
    from accelerate import PartialState  # lazy: heavy dependency (accelerate)

    # Without CUDA, accelerate only forms a multi-process (gloo) group when asked for CPU.
    state = PartialState(cpu=not torch.cuda.is_available())
    if state.num_processes != world:
        raise RuntimeError(
            f"WORLD_SIZE={world} but accelerate formed {state.num_processes} process(es) "
            f"({state.distributed_type}); launch with `accelerate launch` or `torchrun`"
        )
    return state.process_index, state.num_processes, str(state.device), state.wait_for_everyone


# ---------------------------------------------------------------------------- the API
def _run_pending(
    pending: list[tuple[str, int]],
    config: EvalConfig,
    policy_factory: PolicyFactory,
    device: str | None,
    finish: Callable[[list[tuple[dict, dict]]], None],
) -> None:
    """Run the (task, episode) jobs, in this process (workers=1) or a spawned pool, handing each
    finished batch of (record, policy info) to `finish` as it lands."""
    if not pending:
        return
    if config.workers == 1:
        _WORKER.clear()
        _WORKER["policy"] = load_policy_checked(policy_factory, device, config.dtype)
        _WORKER["envs"] = {}
        try:  # in this process: each record is written (and counted) as its episode ends
            for result in iter_jobs(pending, config):
                finish([result])
        finally:
            _close_worker()
        return
    chunk = chunk_size(len(pending), config.workers, config.batch_episodes)  # records stream back per chunk
    ctx = _workers.mp_context("spawn")
    with (
        _workers.worker_environment(1),
        ProcessPoolExecutor(
            config.workers,
            mp_context=ctx,
            initializer=_worker_init,
            initargs=(policy_factory, device, 1, config.dtype),
        ) as pool,
    ):
        chunks = [pending[i : i + chunk] for i in range(0, len(pending), chunk)]
        in_flight = set()
        while chunks or in_flight:
            while chunks and len(in_flight) < 2 * config.workers:  # bounded: results stream in
                in_flight.add(pool.submit(run_jobs, chunks.pop(0), config))
            finished, in_flight = wait(in_flight, return_when=FIRST_COMPLETED)
            for fut in finished:
                finish(fut.result())


def evaluate(
    policy_factory: PolicyFactory,
    tasks: Sequence[str],
    episodes: int = 50,
    seed: int = 0,
    out_dir: str | os.PathLike = "eval",
    *,
    workers: int = 1,
    batch_episodes: int = 8,
    dtype: str = "auto",
    render: str = "needed",
    image_size: int | None = None,
    max_steps: int | None = None,
    n_action_steps: int | None = None,
    video: bool = False,
    video_episodes: int | None = None,
    policy_name: str = "policy",
    device: str | None = None,
    progress: bool = True,
) -> dict:
    """Evaluate the policy made by `policy_factory` on `tasks` x `episodes` evaluation layouts.

    `policy_factory` is called once per worker process (so it must be picklable when workers > 1,
    e.g. `functools.partial(robot_dift.policy.load_policy, path)`). Resumes from `out_dir`.
    Returns the results dict also written to `out_dir/results.json`.
    """

    config = EvalConfig(
        tasks=tuple(tasks),
        out_dir=str(out_dir),
        episodes=episodes,
        seed=seed,
        workers=workers,
        batch_episodes=batch_episodes,
        dtype=dtype,
        render=render,
        image_size=image_size,
        max_steps=max_steps,
        n_action_steps=n_action_steps,
        video=video,
        video_episodes=video_episodes,
        policy_name=policy_name,
        device=device,
    )
    check_libero_episodes(config.tasks, config.episodes)
    for task in dict.fromkeys(config.tasks):  # a missing simulator fails before any work
        check_available(task)
    out = Path(out_dir)
    rank, world, dist_device, barrier = _distributed()
    device = device or dist_device
    out.mkdir(parents=True, exist_ok=True)
    check_config(out, config, write=rank == 0)
    barrier()

    done = {(r["task"], r["episode"]) for r in read_records(out)}
    all_jobs = [(t, e) for t in config.tasks for e in range(config.episodes)]
    pending = [job for i, job in enumerate(all_jobs) if i % world == rank and job not in done]
    if done and rank == 0:
        print(f"eval: resuming in {out}: {len(done)} episodes already recorded, {len(pending)} to run")

    writer = RecordWriter(out / (RECORDS if world == 1 else f"episodes.rank{rank}.jsonl"))
    bar = tqdm(
        total=len(pending),
        desc=f"eval[{rank}]" if world > 1 else "eval",
        unit="ep",
        disable=not progress,
        position=rank,
        dynamic_ncols=True,
        # episodes land in batches (a worker's chunk at once): the ETA is an EMA of the rate over
        # batches finished (each update below is one batch), not over refreshes between them
        smoothing=0.1,
        mininterval=0,
    )
    successes, info = 0, None
    start = time.perf_counter()

    def finish(results: list[tuple[dict, dict]]) -> None:
        nonlocal successes, info
        for record, pinfo in results:
            writer.write(record)
            successes += record["success"]
            info = pinfo
        bar.set_postfix(success=f"{successes}/{bar.n + len(results)}", refresh=False)
        bar.update(len(results))

    try:
        _run_pending(pending, config, policy_factory, device, finish)
    finally:
        bar.close()
        writer.close()
    seconds = time.perf_counter() - start
    if info is not None and rank == 0:
        write_json_atomic(out / POLICY_INFO, info)
    barrier()

    records = read_records(out)
    result = summarize(records, config.tasks, config.episodes)
    result["name"] = config.policy_name
    result["config"] = {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(config).items()}
    result["policy"] = json.loads((out / POLICY_INFO).read_text()) if (out / POLICY_INFO).exists() else info
    result["run"] = {
        "new_episodes": len(pending),
        "wall_seconds": round(seconds, 3),
        "episodes_per_minute": round(60.0 * len(pending) / seconds, 3) if pending and seconds > 0 else None,
        "workers": config.workers,
        "batch_episodes": config.batch_episodes,
        "world_size": world,
        "rank": rank,
    }
    if rank == 0:
        if world > 1:  # merge every rank's records into episodes.jsonl
            write_text_atomic(out / RECORDS, "".join(json.dumps(r) + "\n" for r in records))
        write_json_atomic(out / RESULTS_JSON, result)
        write_text_atomic(out / RESULTS_MD, results_markdown_for(result, config.policy_name))
    return result
