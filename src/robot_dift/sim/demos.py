"""Scripted-expert MetaWorld demonstrations written as a robomimic-layout HDF5 file.

    robot-dift demos --suite mw-cpu --episodes 20 --out demos.hdf5 --size 128 --workers 2

For every task, attempts 0, 1, 2, ... run MetaWorld's scripted expert on the *training* layouts
(`layout_seed(task, "train", attempt, seed)`) until `episodes` attempts have succeeded (or
`max_attempts` is reached); only successful episodes are kept, and the kept ones are the
lowest-numbered successful attempts, so the file does not depend on worker scheduling. An
episode stops `steps_after_success` steps after the first success (no long idle tails) or at
`max_steps`. Each step records the observation *before* the action with that action (robomimic).

Resumable: each attempt is written atomically as its own shard under `<out>.partial/`; a re-run
with the same arguments reuses every shard on disk and simulates only what is missing, so an
interrupted run loses at most the attempts in flight and never duplicates one. A manifest in the
shard folder refuses a resume whose arguments would change the episodes. The final file is
written to a temporary name and moved into place; the shards are then removed (keep them with
`--keep-shards` to extend the dataset later with a larger `--episodes`).

next_obs (robomimic's `SequenceDataset` loads it by default) is built when the final file is
assembled: next_obs[t] = obs[t + 1], and for the last step the observation after the final
action, recorded in the shard (as robomimic's dataset_states_to_obs.py does by playing the final
action). `--no-next-obs` leaves it out (about half the file); robomimic then needs
`SequenceDataset(..., load_next_obs=False)`. It changes no episode, so a resume may switch it.

Layout (the dataset readers in `robot_dift.data` read exactly this):

    data.attrs["env_args"]   JSON {"env_name": task or "multi", "type": "metaworld",
                                   "env_kwargs": {"cameras", "image_size", "tasks", ...}}
    data.attrs["total"]      total number of samples
    data/demo_<i>.attrs      num_samples, task, instruction, seed (layout seed), success, attempt
    data/demo_<i>/actions            (T, 4) float32
    data/demo_<i>/obs/<cam>_image    (T, h, w, 3) uint8, upright
    data/demo_<i>/obs/robot0_proprio (T, 4) float32 (MetaWorld obs[:4])
    data/demo_<i>/obs/object_state   (T, 14) float32, only with extra_obs=("object_state",) (`--extra-obs
                                     object_state`): the objects' poses the env knows (MetaWorld obs[4:18],
                                     `MetaWorldEnv.object_state`), what the oracle-state arm reads
    data/demo_<i>/next_obs/<key>     the same keys and shapes: the observation after action t
    data/demo_<i>/states             (T, nq + nv) float64 (MuJoCo qpos, qvel)
    data/demo_<i>/rewards (T,) float32, dones (T,) uint8 (1 at success steps and the last step)
    mask/<task>, mask/train          arrays of demo names (robomimic filter keys)
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import sys
import time
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from robot_dift.io_utils import atomic_file, write_json_atomic
from robot_dift.sim import _workers
from robot_dift.sim.base import EnvConfig
from robot_dift.sim.suites import backend_of

MANIFEST = "manifest.json"
COMPRESSIONS = ("none", "lzf", "gzip")
# low-dim observation keys of the env a demo can record besides robot0_proprio (obs[key] -> obs/<key>)
EXTRA_OBS = ("object_state",)


def shard_dir_of(out: str | Path) -> Path:
    """Where a collection into `out` keeps its finished attempts until the dataset is written."""
    return Path(str(out) + ".partial")


@dataclass(frozen=True)
class DemoConfig:
    """What to generate. Fields in `EPISODE_FIELDS` fix the content of each episode."""

    tasks: tuple[str, ...]
    episodes: int  # successful demonstrations wanted per task
    out: str
    image_size: int = 128
    cameras: tuple[str, ...] = ("corner", "gripperPOV")
    seed: int = 0
    max_steps: int = 300
    steps_after_success: int = 10
    max_attempts: int | None = None  # per task; None: 2 * episodes + 10
    workers: int = 1
    compression: str = "lzf"
    keep_shards: bool = False
    next_obs: bool = True  # write data/demo_<i>/next_obs (robomimic's default load_next_obs=True)
    extra_obs: tuple[str, ...] = ()  # env observation keys recorded as obs/<key> too (EXTRA_OBS)

    def __post_init__(self) -> None:
        object.__setattr__(self, "tasks", tuple(self.tasks))
        object.__setattr__(self, "cameras", tuple(self.cameras))
        if isinstance(self.extra_obs, str):
            raise ValueError(
                f"extra_obs must be a tuple of observation keys, got the string {self.extra_obs!r}"
            )
        object.__setattr__(self, "extra_obs", tuple(self.extra_obs))
        bad = [k for k in self.extra_obs if k not in EXTRA_OBS]
        if bad or len(set(self.extra_obs)) != len(self.extra_obs):
            raise ValueError(f"extra_obs={self.extra_obs}: distinct keys among {EXTRA_OBS}")
        if not self.tasks:
            raise ValueError("no tasks given")
        for task in self.tasks:
            if backend_of(task) != "metaworld":
                raise ValueError(f"scripted demonstrations exist only for MetaWorld tasks; got {task!r}")
        if self.episodes < 1:
            raise ValueError(f"episodes must be >= 1, got {self.episodes=}")
        if self.max_steps < 1 or self.steps_after_success < 0:
            raise ValueError(
                f"need max_steps >= 1 and steps_after_success >= 0, got {self.max_steps=}, {self.steps_after_success=}"
            )
        if self.max_attempts is not None and self.max_attempts < self.episodes:
            raise ValueError(f"max_attempts must be >= episodes, got {self.max_attempts=} < {self.episodes=}")
        if self.workers < 1:
            raise ValueError(f"workers must be >= 1, got {self.workers=}")
        if self.compression not in COMPRESSIONS:
            raise ValueError(f"compression must be one of {COMPRESSIONS}, got {self.compression!r}")
        if not str(self.out).endswith((".hdf5", ".h5")):
            raise ValueError(f"--out must name an .hdf5 (or .h5) file, got {self.out!r}")

    @property
    def attempts_cap(self) -> int:
        return self.max_attempts if self.max_attempts is not None else 2 * self.episodes + 10

    @property
    def shard_dir(self) -> Path:
        return shard_dir_of(self.out)


# Fields that change what an attempt's episode contains: a resume must match them exactly.
EPISODE_FIELDS = (
    "image_size", "cameras", "seed", "max_steps", "steps_after_success", "compression", "extra_obs"
)  # fmt: skip
# what a manifest written before a field existed held for it (older shards recorded no extra_obs)
_MANIFEST_DEFAULTS = {"extra_obs": []}
# Shard layout version, in the manifest. 2: shards hold final_obs (the observation after the last
# action) for next_obs; shards of format 1 lack it and cannot be resumed.
SHARD_FORMAT = 2
FINAL_OBS = "final_obs"


# ---------------------------------------------------------------------------- one episode
def record_episode(
    env, attempt: int, max_steps: int, steps_after_success: int, extra_obs: tuple[str, ...] = ()
) -> dict:
    """Run the scripted expert for one episode; returns arrays (T, ...) and attributes.

    `extra_obs`: observation keys recorded besides the images and the state (e.g. "object_state")."""
    obs, info = env.reset(options={"episode": attempt})
    missing = [k for k in extra_obs if k not in obs]
    if missing:
        raise ValueError(f"{type(env).__name__} observations have no {missing}; they have {sorted(obs)}")
    extra = {k: [] for k in extra_obs}
    images = {cam: [] for cam in env.camera_names}
    proprio, actions, states, rewards, successes = [], [], [], [], []
    first_success = None
    for t in range(max_steps):
        for cam in env.camera_names:
            images[cam].append(obs["images"][cam])
        proprio.append(obs["state"])
        for k in extra_obs:
            extra[k].append(obs[k])
        states.append(env.sim_state())
        action = env.expert_action()
        obs, reward, _, truncated, step_info = env.step(action)
        actions.append(action)
        rewards.append(reward)
        successes.append(step_info["success"])
        if step_info["success"] and first_success is None:
            first_success = t
        if first_success is not None and t - first_success >= steps_after_success:
            break
        if truncated:
            break
    # obs is now the observation after the last action: next_obs of the last step
    dones = np.asarray(successes, dtype=np.uint8)
    dones[-1] = 1
    return {
        "images": {cam: np.stack(frames) for cam, frames in images.items()},  # (T, h, w, 3) uint8
        "proprio": np.stack(proprio).astype(np.float32),  # (T, 4)
        "final_images": {cam: obs["images"][cam][None] for cam in env.camera_names},  # (1, h, w, 3)
        "final_proprio": np.asarray(obs["state"], dtype=np.float32)[None],  # (1, 4)
        "extra": {k: np.stack(v).astype(np.float32) for k, v in extra.items()},  # (T, d)
        "final_extra": {k: np.asarray(obs[k], dtype=np.float32)[None] for k in extra_obs},  # (1, d)
        "actions": np.stack(actions).astype(np.float32),  # (T, 4)
        "states": np.stack(states).astype(np.float64),  # (T, nq + nv)
        "rewards": np.asarray(rewards, dtype=np.float32),  # (T,)
        "dones": dones,  # (T,)
        "success": first_success is not None,
        "first_success_step": -1 if first_success is None else first_success,
        "layout_seed": int(info["layout_seed"]),
        "instruction": env.instruction,
    }


def _write_shard(path: Path, task: str, attempt: int, episode: dict, compression: str) -> None:
    """Write one attempt atomically: a successful one with its arrays, a failed one as attributes."""
    import h5py  # lazy: heavy dependency (h5py)

    comp = None if compression == "none" else compression
    with atomic_file(path, fsync=False) as tmp, h5py.File(tmp, "w") as f:
        g = f.create_group("demo")
        g.attrs.update(
            num_samples=int(len(episode["actions"])),
            task=task,
            instruction=episode["instruction"],
            seed=episode["layout_seed"],
            success=bool(episode["success"]),
            attempt=int(attempt),
            first_success_step=int(episode["first_success_step"]),
        )
        if episode["success"]:
            g.create_dataset("actions", data=episode["actions"])
            g.create_dataset("states", data=episode["states"])
            g.create_dataset("rewards", data=episode["rewards"])
            g.create_dataset("dones", data=episode["dones"])
            obs = g.create_group("obs")
            for cam, frames in episode["images"].items():
                obs.create_dataset(
                    f"{cam}_image", data=frames, chunks=(1, *frames.shape[1:]), compression=comp
                )
            obs.create_dataset("robot0_proprio", data=episode["proprio"])
            for key, values in episode["extra"].items():
                obs.create_dataset(key, data=values)
            final = g.create_group(FINAL_OBS)
            for cam, frame in episode["final_images"].items():
                final.create_dataset(f"{cam}_image", data=frame)
            final.create_dataset("robot0_proprio", data=episode["final_proprio"])
            for key, value in episode["final_extra"].items():
                final.create_dataset(key, data=value)


def shard_path(shard_dir: Path, task: str, attempt: int) -> Path:
    return shard_dir / task / f"attempt_{attempt:06d}.hdf5"


# ---------------------------------------------------------------------------- workers
_WORKER_ENVS: dict = {}


def _worker_init() -> None:
    _workers.limit_threads(1)


def run_attempt(config: DemoConfig, task: str, attempt: int) -> tuple[str, int, bool, int]:
    """Simulate and write one attempt's shard; returns (task, attempt, success, num_samples)."""
    # lazy: keeps 'demos --help' free of gymnasium/mujoco
    from robot_dift.sim.metaworld_env import MetaWorldEnv

    key = (task, config.cameras, config.image_size, config.seed, config.max_steps)
    env = _WORKER_ENVS.get(key)
    if env is None:
        env_config = EnvConfig(
            task,
            cameras=config.cameras,
            image_size=config.image_size,
            split="train",
            seed=config.seed,
            max_steps=config.max_steps,
        )
        env = _WORKER_ENVS[key] = MetaWorldEnv(env_config)
    episode = record_episode(env, attempt, config.max_steps, config.steps_after_success, config.extra_obs)
    path = shard_path(config.shard_dir, task, attempt)
    path.parent.mkdir(parents=True, exist_ok=True)
    _write_shard(path, task, attempt, episode, config.compression)
    return task, attempt, bool(episode["success"]), len(episode["actions"])


def close_worker_envs() -> None:
    for env in _WORKER_ENVS.values():
        env.close()
    _WORKER_ENVS.clear()


# ---------------------------------------------------------------------------- resume state
def _manifest_of(config: DemoConfig) -> dict:
    return {name: getattr(config, name) for name in EPISODE_FIELDS} | {"format": SHARD_FORMAT}


def _check_or_write_manifest(config: DemoConfig) -> None:
    shard_dir = config.shard_dir
    path = shard_dir / MANIFEST
    want = json.loads(json.dumps(_manifest_of(config)))  # tuples -> lists, as stored
    if path.exists():
        have = json.loads(path.read_text())
        if have.get("format") != SHARD_FORMAT:
            raise ValueError(
                f"{shard_dir} holds shards of format {have.get('format')!r}, written by an older robot-dift "
                f"(this one writes format {SHARD_FORMAT}, with the final observation for next_obs); "
                f"delete {shard_dir} to start over"
            )
        have = {**_MANIFEST_DEFAULTS, **have}
        diff = {k: (have.get(k), want[k]) for k in want if have.get(k) != want[k]}
        if diff:
            changes = ", ".join(f"{k}: on disk {a!r} vs now {b!r}" for k, (a, b) in diff.items())
            raise ValueError(
                f"{shard_dir} holds episodes generated with other settings ({changes}). Re-run with the "
                f"original settings to resume, or delete {shard_dir} to start over."
            )
        return
    write_json_atomic(path, want, indent=1, fsync=False)


def scan_shards(config: DemoConfig) -> tuple[dict[str, dict[int, tuple[bool, int]]], int]:
    """Attempts already on disk per task: {task: {attempt: (success, num_samples)}}, and how many
    unreadable or half-written files were removed (they are simulated again)."""
    import h5py  # lazy: heavy dependency (h5py)

    done: dict[str, dict[int, tuple[bool, int]]] = {task: {} for task in config.tasks}
    removed = 0
    for task in config.tasks:
        folder = config.shard_dir / task
        if not folder.is_dir():
            continue
        for path in sorted(folder.iterdir()):
            if ".tmp" in path.name:  # a write interrupted before its rename
                path.unlink()
                removed += 1
                continue
            if not (path.name.startswith("attempt_") and path.suffix == ".hdf5"):
                continue
            try:
                with h5py.File(path, "r") as f:
                    attrs = f["demo"].attrs
                    done[task][int(attrs["attempt"])] = (bool(attrs["success"]), int(attrs["num_samples"]))
            except (OSError, KeyError) as err:
                print(f"demos: removing unreadable shard {path} ({err})", file=sys.stderr)
                path.unlink()
                removed += 1
    return done, removed


# ---------------------------------------------------------------------------- scheduling
def _next_jobs(config: DemoConfig, done: dict, in_flight: dict) -> list[tuple[str, int]]:
    """Attempts to start now so that every task can still reach `episodes` successes."""
    jobs = []
    for task in config.tasks:
        successes = sum(ok for ok, _ in done[task].values())
        running = [a for (t, a) in in_flight.values() if t == task]
        need = config.episodes - successes - len(running)
        attempt = 0
        while need > 0:
            if attempt >= config.attempts_cap:
                break
            if attempt not in done[task] and attempt not in running:
                jobs.append((task, attempt))
                running.append(attempt)
                need -= 1
            attempt += 1
    return jobs


def generate_demos(config: DemoConfig, progress: bool = True) -> dict:
    """Generate (or resume) the demonstrations of `config`; returns a summary (also stored in
    the file as data.attrs["generation"])."""
    from tqdm import tqdm  # lazy: keeps 'demos --help' free of tqdm

    out = Path(config.out)
    if out.exists() and not config.shard_dir.exists():
        raise FileExistsError(f"{out} already exists; delete it (or pass --overwrite) to generate it again")
    _check_or_write_manifest(config)
    done, removed = scan_shards(config)
    on_disk = sum(len(v) for v in done.values())
    if on_disk or removed:
        print(
            f"demos: resuming from {config.shard_dir}: {on_disk} attempts on disk, {removed} broken files removed"
        )

    start = time.perf_counter()
    new_attempts = {task: 0 for task in config.tasks}
    target = config.episodes * len(config.tasks)

    def kept_now() -> int:
        return sum(min(config.episodes, sum(ok for ok, _ in d.values())) for d in done.values())

    bar = tqdm(
        total=target, initial=kept_now(), desc="demos", unit="demo", disable=not progress, dynamic_ncols=True
    )

    def record(task: str, attempt: int, success: bool, samples: int) -> None:
        before = kept_now()
        done[task][attempt] = (success, samples)
        new_attempts[task] += 1
        bar.update(kept_now() - before)
        bar.set_postfix(
            attempts=sum(len(v) for v in done.values()),
            failed=sum(not ok for d in done.values() for ok, _ in d.values()),
        )

    try:
        if config.workers == 1:
            try:
                while jobs := _next_jobs(config, done, {}):
                    for task, attempt in jobs:
                        record(*run_attempt(config, task, attempt))
            finally:
                close_worker_envs()
        else:
            ctx = _workers.mp_context("spawn")
            with (
                _workers.worker_environment(1),
                ProcessPoolExecutor(config.workers, mp_context=ctx, initializer=_worker_init) as pool,
            ):
                in_flight: dict[Future, tuple[str, int]] = {}
                while True:
                    for task, attempt in _next_jobs(config, done, in_flight):
                        in_flight[pool.submit(run_attempt, config, task, attempt)] = (task, attempt)
                    if not in_flight:
                        break
                    finished, _ = wait(in_flight, return_when=FIRST_COMPLETED)
                    for fut in finished:
                        in_flight.pop(fut)
                        record(*fut.result())
    finally:
        bar.close()

    seconds = time.perf_counter() - start
    summary = _merge(config, done, seconds, new_attempts)
    if not config.keep_shards:
        shutil.rmtree(config.shard_dir)
    return summary


# ---------------------------------------------------------------------------- final file
def _merge(config: DemoConfig, done: dict, seconds: float, new_attempts: dict) -> dict:
    import h5py  # lazy: heavy dependency (h5py)

    out = Path(config.out)
    per_task, names_by_task, total, index = {}, {}, 0, 0
    with atomic_file(out, fsync=False) as tmp, h5py.File(tmp, "w") as f:
        data = f.create_group("data")
        for task in config.tasks:
            kept = sorted(a for a, (ok, _) in done[task].items() if ok)[: config.episodes]
            names = []
            for attempt in kept:
                with h5py.File(shard_path(config.shard_dir, task, attempt), "r") as shard:
                    name = f"demo_{index}"
                    _copy_demo(shard["demo"], data, name, config.next_obs)
                total += int(data[name].attrs["num_samples"])
                names.append(name)
                index += 1
            names_by_task[task] = names
            attempts = len(done[task])
            per_task[task] = {
                "attempts": attempts,
                "kept": len(names),
                "success_rate": (sum(ok for ok, _ in done[task].values()) / attempts) if attempts else 0.0,
                "new_attempts": new_attempts[task],
                "short": len(names) < config.episodes,
            }
        mask = f.create_group("mask")
        for task, names in names_by_task.items():
            mask.create_dataset(task, data=np.array(names, dtype="S"))
        mask.create_dataset(
            "train", data=np.array([n for ns in names_by_task.values() for n in ns], dtype="S")
        )
        env_kwargs = {
            "tasks": list(config.tasks),
            "cameras": list(config.cameras),
            "image_size": config.image_size,
            "split": "train",
            "seed": config.seed,
            "max_steps": config.max_steps,
            "steps_after_success": config.steps_after_success,
            **({"extra_obs": list(config.extra_obs)} if config.extra_obs else {}),
        }
        env_name = config.tasks[0] if len(config.tasks) == 1 else "multi"
        data.attrs["env_args"] = json.dumps(
            {"env_name": env_name, "type": "metaworld", "env_kwargs": env_kwargs}
        )
        data.attrs["total"] = total
        summary = {
            "out": str(out),
            "tasks": per_task,
            "demos": index,
            "samples": total,
            "seconds_this_run": seconds,
            "episodes_per_minute_this_run": 60.0 * sum(new_attempts.values()) / seconds
            if seconds > 0
            else None,
            "config": {
                k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(config).items()
            },
        }
        data.attrs["generation"] = json.dumps(summary)
    return summary


def _copy_demo(src, data, name: str, next_obs: bool) -> None:
    """Copy a shard's demo group to data/<name>, without final_obs; with next_obs when asked.

    next_obs/<key> = obs/<key>[1:] followed by final_obs/<key>, stored like obs/<key> (same
    dtype, chunks and compression).
    """
    demo = data.create_group(name)
    demo.attrs.update(src.attrs)
    for key in src:
        if key != FINAL_OBS:
            src.copy(src[key], demo, name=key)
    if not next_obs:
        return
    nxt = demo.create_group("next_obs")
    for key, ds in src["obs"].items():
        values = np.concatenate([ds[1:], src[FINAL_OBS][key][()]], axis=0)  # (T, ...)
        nxt.create_dataset(
            key,
            data=values,
            chunks=ds.chunks,
            compression=ds.compression,
            compression_opts=ds.compression_opts,
        )


def format_summary(summary: dict) -> str:
    lines = [f"{'task':<30}{'attempts':>9}{'kept':>6}{'expert success':>16}", "-" * 61]
    for task, s in summary["tasks"].items():
        flag = "  (max attempts reached)" if s["short"] else ""
        lines.append(f"{task:<30}{s['attempts']:>9}{s['kept']:>6}{s['success_rate']:>16.2f}{flag}")
    lines.append("-" * 61)
    lines.append(f"{summary['demos']} demonstrations, {summary['samples']} samples -> {summary['out']}")
    if summary["episodes_per_minute_this_run"]:
        lines.append(
            f"{summary['episodes_per_minute_this_run']:.1f} episodes/minute this run ({summary['seconds_this_run']:.1f} s)"
        )
    return "\n".join(lines)
