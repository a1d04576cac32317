"""Closed-loop evaluation of any `VisuomotorPolicy` on a task suite: resumable, parallel, sharded.

    robot-dift eval --policy runs/policy --suite mw-24 --episodes 50 --workers 2 --out runs/eval
    robot-dift eval --policy scripted-expert --suite mw-cpu --episodes 10 --out runs/expert

The loop (Diffusion Policy's): keep the last To observations (the first one repeated to fill the
window at the start of an episode), call `policy.predict_action_chunk` -> (1, Ta, Da), execute
the Ta actions (or the first `n_action_steps` of them), re-plan. An episode succeeds if
`info["success"]` is ever true within `max_steps` environment steps; it stops there. Episodes
use the simulator's held-out *evaluation* layouts (`robot_dift.sim.layouts`), never a layout a
demonstration was recorded in.

Outputs in `--out DIR`:
    episodes.jsonl   one record per finished episode, appended with flush + fsync; a re-run with
                     the same settings skips every (task, episode) already recorded
    results.json     per-task, per-category, average and contact-sensitive average success
    results.md       the same in the layout of the paper's Table 1, then per task
    videos/          with --video: MP4 per episode, views side by side
    eval_config.json the settings a resume must match

Parallelism: `workers` processes (spawn), each loading the policy once through the picklable
`policy_factory`. On several GPUs launch under accelerate (or torchrun; on CPU-only machines
torchrun forms a gloo group), e.g.

    accelerate launch --num_processes 8 -m robot_dift.cli eval --policy runs/policy --suite mw-24 --out runs/eval
    torchrun --nproc_per_node 2 -m robot_dift.cli eval --policy scripted-expert --suite mw-cpu --out runs/eval

each rank takes episodes i with i % world_size == rank (of the full task x episode list), puts the
policy on its device, appends to `episodes.rank<r>.jsonl`; after a barrier rank 0 merges the
records into `episodes.jsonl` and writes the results.
"""

from __future__ import annotations

import argparse
import functools
import hashlib
import json
import os
import sys
import time
from collections import deque
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from robot_dift.eval.report import results_markdown, summarize
from robot_dift.sim import _workers
from robot_dift.sim.suites import DEFAULT_SUITE, backend_of, resolve_tasks

RECORDS = "episodes.jsonl"
CONFIG = "eval_config.json"
POLICY_INFO = "policy.json"
RESULTS_JSON = "results.json"
RESULTS_MD = "results.md"
# episode length caps when --max-steps is not given (MetaWorld: the demos' cap; LIBERO-10 and
# RoboCasa: their usual evaluation horizons)
DEFAULT_MAX_STEPS = {"metaworld": 300, "libero": 520, "robocasa": 500}
EXPERT_POLICY = "scripted-expert"

PolicyFactory = Callable[[], object]


@dataclass(frozen=True)
class EvalConfig:
    """Settings of one evaluation. `FINGERPRINT` fields must match for a resume."""

    tasks: tuple[str, ...]
    out_dir: str
    episodes: int = 50
    seed: int = 0
    workers: int = 1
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
        if self.episodes < 1:
            raise ValueError(f"episodes must be >= 1, got {self.episodes=}")
        if self.workers < 1:
            raise ValueError(f"workers must be >= 1, got {self.workers=}")
        for name in ("image_size", "max_steps", "n_action_steps", "video_episodes"):
            value = getattr(self, name)
            if value is not None and value < 1:
                raise ValueError(f"{name} must be >= 1 (or None), got {value}")
        if self.seed < 0:
            raise ValueError(f"seed must be >= 0, got {self.seed=}")

    def max_steps_for(self, task: str) -> int:
        return self.max_steps if self.max_steps is not None else DEFAULT_MAX_STEPS[backend_of(task)]


FINGERPRINT = ("seed", "image_size", "max_steps", "n_action_steps", "policy_name")


# ---------------------------------------------------------------------------- observation batch
def build_obs_batch(history: Sequence[dict], n_real: int, policy, instruction: str) -> dict:
    """Observation batch (B = 1) from the last To frames, oldest first (keys: robot_dift.constants).

    history: To entries {"obs": env observation, "env_state": (Dz,) or None}; the first entries
    repeat the episode's first frame until To real frames exist (n_real of them are real).
    """
    import torch

    from robot_dift.constants import OBS_ENV_STATE, OBS_IMAGES, OBS_IS_PAD, OBS_STATE, TASK

    to = len(history)
    cams = tuple(policy.camera_names)
    images = np.stack(
        [np.stack([h["obs"]["images"][cam] for cam in cams]) for h in history]
    )  # (To, V, h, w, 3)
    batch = {
        OBS_IMAGES: torch.from_numpy(images)
        .permute(0, 1, 4, 2, 3)
        .unsqueeze(0)
        .contiguous(),  # (1, To, V, 3, h, w)
        TASK: [instruction],
        OBS_IS_PAD: (torch.arange(to) < to - min(n_real, to)).unsqueeze(0),  # (1, To) bool
    }
    if policy.use_state:
        state = np.stack([h["obs"]["state"] for h in history]).astype(np.float32)  # (To, Ds)
        batch[OBS_STATE] = torch.from_numpy(state).unsqueeze(0)  # (1, To, Ds)
    if getattr(policy, "use_env_state", False):
        env_state = np.stack([h["env_state"] for h in history]).astype(np.float32)  # (To, Dz)
        batch[OBS_ENV_STATE] = torch.from_numpy(env_state).unsqueeze(0)  # (1, To, Dz)
    return batch


def episode_generator_seed(seed: int, task: str, episode: int) -> int:
    """Seed of the policy's sampling noise in one episode (independent of scheduling)."""
    digest = hashlib.blake2b(f"policy-noise/{task}/{seed}/{episode}".encode(), digest_size=8).digest()
    return int.from_bytes(digest, "little") & 0x7FFF_FFFF_FFFF_FFFF


def _policy_device(policy):
    import torch

    device = getattr(policy, "device", None)
    if device is not None:
        return torch.device(device)
    if isinstance(policy, torch.nn.Module):
        for tensor in (*policy.parameters(), *policy.buffers()):
            return tensor.device
    return torch.device("cpu")


def run_episode(
    env, policy, task: str, episode: int, config: EvalConfig, record_video: bool
) -> tuple[dict, list]:
    """One closed-loop episode; returns its record and (with record_video) its frames."""
    import torch

    max_steps = config.max_steps_for(task)
    to = int(policy.n_obs_steps)
    n_exec = int(config.n_action_steps or policy.n_action_steps)
    needs_env_state = getattr(policy, "use_env_state", False)
    if needs_env_state and not hasattr(type(env), "full_observation"):
        raise ValueError(
            f"{type(policy).__name__} needs privileged state, which {type(env).__name__} does not expose"
        )
    generator = torch.Generator(device=_policy_device(policy)).manual_seed(
        episode_generator_seed(config.seed, task, episode)
    )
    start = time.perf_counter()

    policy.reset()
    obs, info = env.reset(options={"episode": episode})
    layout = info.get("layout_seed")

    def entry(o: dict) -> dict:
        return {"obs": o, "env_state": env.full_observation if needs_env_state else None}

    history = deque([entry(obs)] * to, maxlen=to)
    n_real, steps, calls, first_success = 1, 0, 0, None
    frames = [_tile(obs, env)] if record_video else []
    while steps < max_steps and first_success is None:
        batch = build_obs_batch(list(history), n_real, policy, env.instruction)
        with torch.inference_mode():
            chunk = policy.predict_action_chunk(batch, generator=generator)
        calls += 1
        chunk = _check_chunk(chunk, n_exec, env.action_dim)  # (n_exec, Da)
        for action in chunk:
            obs, _, _, truncated, info = env.step(action)
            steps += 1
            history.append(entry(obs))
            n_real += 1
            if record_video:
                frames.append(_tile(obs, env))
            if info["success"]:
                first_success = steps
                break
            if truncated or steps >= max_steps:
                break
    record = {
        "task": task,
        "episode": episode,
        "success": first_success is not None,
        "first_success_step": first_success,
        "steps": steps,
        "policy_calls": calls,
        "layout_seed": layout,
        "seconds": time.perf_counter() - start,
    }
    return record, frames


def _tile(obs: dict, env) -> np.ndarray:
    from robot_dift.eval.video import tile_views

    return tile_views(obs["images"], env.camera_names)


def _check_chunk(chunk, n_exec: int, action_dim: int) -> np.ndarray:
    shape = tuple(chunk.shape)
    if len(shape) != 3 or shape[0] != 1 or shape[1] < n_exec or shape[2] != action_dim:
        raise ValueError(
            f"predict_action_chunk returned shape {shape}; expected (1, Ta >= {n_exec}, {action_dim}) "
            f"for this environment"
        )
    actions = chunk[0, :n_exec].detach().float().cpu().numpy()  # (n_exec, Da)
    if not np.all(np.isfinite(actions)):
        raise ValueError(f"predict_action_chunk returned non-finite actions: {actions}")
    return actions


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


def load_policy_checked(policy_factory: PolicyFactory, device: str | None):
    """Call the factory once, move the policy to `device`, check it implements the protocol."""
    from robot_dift.policy.interface import VisuomotorPolicy

    policy = policy_factory()
    if not isinstance(policy, VisuomotorPolicy):
        missing = [a for a in _PROTOCOL_MEMBERS if not hasattr(policy, a)]
        raise TypeError(f"{type(policy).__name__} does not implement VisuomotorPolicy (missing: {missing})")
    if device is not None and hasattr(policy, "to"):
        policy = policy.to(device)
    if hasattr(policy, "eval"):
        policy.eval()
    return policy


def policy_info(policy) -> dict:
    return {
        "type": type(policy).__name__,
        "n_obs_steps": int(policy.n_obs_steps),
        "horizon": int(policy.horizon),
        "n_action_steps": int(policy.n_action_steps),
        "action_dim": int(policy.action_dim),
        "camera_names": list(policy.camera_names),
        "image_size": int(policy.image_size),
        "use_state": bool(policy.use_state),
    }


def _worker_init(policy_factory: PolicyFactory, device: str | None, threads: int) -> None:
    _workers.limit_threads(threads)
    import torch

    torch.set_num_threads(threads)
    _WORKER.clear()
    _WORKER["policy"] = load_policy_checked(policy_factory, device)
    _WORKER["envs"] = {}


def _worker_env(task: str, config: EvalConfig):
    from robot_dift.sim.base import EnvConfig, make_env

    envs = _WORKER["envs"]
    if task not in envs:
        policy = _WORKER["policy"]
        envs[task] = make_env(
            EnvConfig(
                task,
                cameras=tuple(policy.camera_names),
                image_size=config.image_size or int(policy.image_size),
                split="eval",
                seed=config.seed,
                max_steps=config.max_steps_for(task),
            )
        )
    return envs[task]


def run_job(task: str, episode: int, config: EvalConfig) -> tuple[dict, dict]:
    """Run one (task, episode) in this worker; writes its video; returns (record, policy info)."""
    from robot_dift.eval.video import write_mp4

    policy = _WORKER["policy"]
    env = _worker_env(task, config)
    want_video = config.video and (config.video_episodes is None or episode < config.video_episodes)
    record, frames = run_episode(env, policy, task, episode, config, want_video)
    if want_video:
        rel = (
            Path("videos")
            / task
            / f"episode_{episode:03d}_{'success' if record['success'] else 'failure'}.mp4"
        )
        write_mp4(frames, Path(config.out_dir) / rel, fps=config.fps)
        record["video"] = str(rel)
    return record, policy_info(policy)


def _close_worker() -> None:
    for env in _WORKER.get("envs", {}).values():
        env.close()
    _WORKER.clear()


# ---------------------------------------------------------------------------- records on disk
def _repair_jsonl(path: Path) -> None:
    """Drop a half-written last line (a crash between write and newline) before appending."""
    if not path.exists() or path.stat().st_size == 0:
        return
    data = path.read_bytes()
    if not data.endswith(b"\n"):
        keep = data[: data.rfind(b"\n") + 1]
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_bytes(keep)
        os.replace(tmp, path)
        print(f"eval: dropped a half-written record at the end of {path}", file=sys.stderr)


def read_records(out_dir: Path) -> list[dict]:
    """All episode records in `out_dir` (episodes.jsonl and per-rank files), first of each key kept."""
    records, seen = [], set()
    for path in [out_dir / RECORDS, *sorted(out_dir.glob("episodes.rank*.jsonl"))]:
        if not path.exists():
            continue
        lines = path.read_text().splitlines()
        for lineno, line in enumerate(lines, 1):
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
            except json.JSONDecodeError as err:
                if lineno == len(lines):  # torn final line; _repair_jsonl removes it before appending
                    continue
                raise ValueError(f"corrupt episode record at {path}:{lineno}: {err}") from None
            key = (rec["task"], rec["episode"])
            if key not in seen:
                seen.add(key)
                records.append(rec)
    return records


class RecordWriter:
    """Appends one JSON line per episode, flushed and fsynced so a crash loses nothing written."""

    def __init__(self, path: Path):
        _repair_jsonl(path)
        self.path = path
        self._f = open(path, "a", encoding="utf-8")

    def write(self, record: dict) -> None:
        self._f.write(json.dumps(record) + "\n")
        self._f.flush()
        os.fsync(self._f.fileno())

    def close(self) -> None:
        self._f.close()


def _write_json_atomic(path: Path, obj) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2))
    os.replace(tmp, path)


def _check_config(out_dir: Path, config: EvalConfig, write: bool) -> None:
    want = {k: getattr(config, k) for k in FINGERPRINT}
    path = out_dir / CONFIG
    if path.exists():
        have = json.loads(path.read_text())
        diff = {k: (have.get(k), v) for k, v in want.items() if have.get(k) != v}
        if diff:
            changes = ", ".join(f"{k}: on disk {a!r} vs now {b!r}" for k, (a, b) in diff.items())
            raise ValueError(
                f"{out_dir} holds an evaluation with other settings ({changes}); use another --out "
                f"or the original settings to resume"
            )
    elif write:
        _write_json_atomic(path, want)


# ---------------------------------------------------------------------------- distribution
def _distributed():
    """(rank, world size, device, barrier) under `accelerate launch`; (0, 1, None, no-op) otherwise."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1, None, lambda: None
    import torch
    from accelerate import PartialState

    # Without CUDA, accelerate only forms a multi-process (gloo) group when asked for CPU.
    state = PartialState(cpu=not torch.cuda.is_available())
    if state.num_processes != world:
        raise RuntimeError(
            f"WORLD_SIZE={world} but accelerate formed {state.num_processes} process(es) "
            f"({state.distributed_type}); launch with `accelerate launch` or `torchrun`"
        )
    return state.process_index, state.num_processes, str(state.device), state.wait_for_everyone


# ---------------------------------------------------------------------------- the API
def evaluate(
    policy_factory: PolicyFactory,
    tasks: Sequence[str],
    episodes: int = 50,
    seed: int = 0,
    out_dir: str | os.PathLike = "eval",
    *,
    workers: int = 1,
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
    from tqdm import tqdm

    config = EvalConfig(
        tasks=tuple(tasks),
        out_dir=str(out_dir),
        episodes=episodes,
        seed=seed,
        workers=workers,
        image_size=image_size,
        max_steps=max_steps,
        n_action_steps=n_action_steps,
        video=video,
        video_episodes=video_episodes,
        policy_name=policy_name,
        device=device,
    )
    out = Path(out_dir)
    rank, world, dist_device, barrier = _distributed()
    device = device or dist_device
    out.mkdir(parents=True, exist_ok=True)
    _check_config(out, config, write=rank == 0)
    barrier()

    done = {(r["task"], r["episode"]) for r in read_records(out)}
    all_jobs = [(t, e) for t in config.tasks for e in range(config.episodes)]
    pending = [job for i, job in enumerate(all_jobs) if i % world == rank and job not in done]
    if done and rank == 0:
        print(f"eval: resuming in {out}: {len(done)} episodes already recorded, {len(pending)} to run")

    records_path = out / (RECORDS if world == 1 else f"episodes.rank{rank}.jsonl")
    writer = RecordWriter(records_path)
    bar = tqdm(
        total=len(pending),
        desc=f"eval[{rank}]" if world > 1 else "eval",
        unit="ep",
        disable=not progress,
        position=rank,
        dynamic_ncols=True,
    )
    successes, info = 0, None
    start = time.perf_counter()

    def finish(record: dict, pinfo: dict) -> None:
        nonlocal successes, info
        writer.write(record)
        successes += record["success"]
        info = pinfo
        bar.update(1)
        bar.set_postfix(task=record["task"], success=f"{successes}/{bar.n}")

    try:
        if pending and config.workers == 1:
            _WORKER.clear()
            _WORKER["policy"] = load_policy_checked(policy_factory, device)
            _WORKER["envs"] = {}
            try:
                for task, episode in pending:
                    finish(*run_job(task, episode, config))
            finally:
                _close_worker()
        elif pending:
            ctx = _workers.mp_context("spawn")
            with (
                _workers.worker_environment(1),
                ProcessPoolExecutor(
                    config.workers,
                    mp_context=ctx,
                    initializer=_worker_init,
                    initargs=(policy_factory, device, 1),
                ) as pool,
            ):
                queue = list(pending)
                in_flight = {}
                while queue or in_flight:
                    while queue and len(in_flight) < 2 * config.workers:  # bounded: results stream in
                        task, episode = queue.pop(0)
                        in_flight[pool.submit(run_job, task, episode, config)] = (task, episode)
                    finished, _ = wait(in_flight, return_when=FIRST_COMPLETED)
                    for fut in finished:
                        in_flight.pop(fut)
                        finish(*fut.result())
    finally:
        bar.close()
        writer.close()
    seconds = time.perf_counter() - start
    if info is not None and rank == 0:
        _write_json_atomic(out / POLICY_INFO, info)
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
        "world_size": world,
        "rank": rank,
    }
    if rank == 0:
        if world > 1:  # merge every rank's records into episodes.jsonl
            tmp = out / (RECORDS + ".tmp")
            tmp.write_text("".join(json.dumps(r) + "\n" for r in records))
            os.replace(tmp, out / RECORDS)
        _write_json_atomic(out / RESULTS_JSON, result)
        tmp = out / (RESULTS_MD + ".tmp")
        tmp.write_text(results_markdown(result, config.policy_name))
        os.replace(tmp, out / RESULTS_MD)
    return result


# ---------------------------------------------------------------------------- CLI
def register_cli(subparsers) -> None:
    p = subparsers.add_parser(
        "eval",
        help="closed-loop evaluation of a policy on a task suite",
        description=__doc__.split("\n\n")[0]
        + "\n\nResumable: re-run the same command after an interruption.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--policy", required=True, help=f"a saved policy directory, or {EXPERT_POLICY!r} (MetaWorld oracle)"
    )
    which = p.add_mutually_exclusive_group()
    which.add_argument(
        "--suite", help=f"a named suite (default {DEFAULT_SUITE} when --tasks is not given), e.g. mw-24"
    )
    which.add_argument("--tasks", help="comma-separated tasks, e.g. drawer-open-v3,peg-insert-side-v3")
    p.add_argument(
        "--episodes", type=int, default=50, help="evaluation episodes per task (default 50, the paper's)"
    )
    p.add_argument(
        "--seed", type=int, default=0, help="base seed of the evaluation layouts and policy noise (default 0)"
    )
    p.add_argument(
        "--workers", type=int, default=1, help="worker processes, each loading the policy once (default 1)"
    )
    p.add_argument(
        "--size", type=int, default=None, help="render size in pixels (default: the policy's image_size)"
    )
    p.add_argument(
        "--max-steps",
        type=int,
        default=None,
        help="episode cap in env steps (default: MetaWorld 300, LIBERO 520, RoboCasa 500)",
    )
    p.add_argument(
        "--execute",
        type=int,
        default=None,
        help="actions executed per predicted chunk (default: the policy's Ta)",
    )
    p.add_argument("--video", action="store_true", help="write MP4 videos of the rollouts under OUT/videos")
    p.add_argument(
        "--video-episodes",
        type=int,
        default=None,
        help="with --video: only episodes below this index per task",
    )
    p.add_argument(
        "--device",
        default=None,
        help="move the policy to this torch device (default: as loaded; accelerate: the rank's)",
    )
    p.add_argument(
        "--name", default=None, help="policy name in the tables (default: the --policy folder name)"
    )
    p.add_argument("--out", required=True, help="output directory (episodes.jsonl, results.json, results.md)")
    p.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    suite = args.suite if args.suite or args.tasks else DEFAULT_SUITE
    try:
        tasks = resolve_tasks(suite=suite if not args.tasks else None, tasks=args.tasks)
    except ValueError as err:
        print(f"robot-dift eval: {err}", file=sys.stderr)
        return 2
    if args.policy == EXPERT_POLICY:
        from robot_dift.eval.expert_policy import ScriptedExpertPolicy

        factory = functools.partial(
            ScriptedExpertPolicy, n_action_steps=args.execute or 1, image_size=args.size or 128
        )
        name = args.name or EXPERT_POLICY
    else:
        if not Path(args.policy).is_dir():
            print(
                f"robot-dift eval: --policy {args.policy!r} is not a directory (or {EXPERT_POLICY!r})",
                file=sys.stderr,
            )
            return 2
        from robot_dift.policy import load_policy

        factory = functools.partial(load_policy, str(Path(args.policy).resolve()))
        name = args.name or Path(args.policy).resolve().name
    try:
        result = evaluate(
            factory,
            tasks,
            episodes=args.episodes,
            seed=args.seed,
            out_dir=args.out,
            workers=args.workers,
            image_size=args.size,
            max_steps=args.max_steps,
            n_action_steps=args.execute,
            video=args.video,
            video_episodes=args.video_episodes,
            policy_name=name,
            device=args.device,
        )
    except ValueError as err:
        print(f"robot-dift eval: {err}", file=sys.stderr)
        return 2
    if result["run"]["rank"] == 0:
        print(Path(args.out, RESULTS_MD).read_text())
    return 0
