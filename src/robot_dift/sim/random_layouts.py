"""Frames from seeded random MetaWorld training layouts, along noisy scripted-expert trajectories.

Pretraining data beyond the demonstrations (the tiny teacher and the encoder stand-ins see more
scenes than the policy is trained on): layout j of each task is reset (`split="train"`, layout
base seed `RANDOM_LAYOUT_BASE_SEED + seed`, so never a demonstration layout of `robot-dift demos`
at its default base seed 0, and never an evaluation layout), the scripted expert is run with
Gaussian action noise (std `ACTION_NOISE_STD`), and every camera is rendered at the start and
after 5-40 random steps, `SNAPSHOTS_PER_LAYOUT` times.

    chunks, captions, held, source = render_random_layout_frames(
        DEFAULT_RANDOM_LAYOUT_TASKS, 600, 64, ("corner", "gripperPOV"), val_fraction=0.1, seed=0)
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
from tqdm import tqdm

from robot_dift.sim.base import EnvConfig
from robot_dift.sim.suites import backend_of, check_task

# Ten MetaWorld tasks whose scenes widen what a pretrained model has seen (docs/facts.md section 7 used
# 10 tasks beyond the 3 demonstration tasks). Only training layouts are rendered.
DEFAULT_RANDOM_LAYOUT_TASKS: tuple[str, ...] = (
    "reach-v3",
    "push-v3",
    "pick-place-v3",
    "door-open-v3",
    "window-open-v3",
    "faucet-open-v3",
    "coffee-button-v3",
    "handle-press-v3",
    "plate-slide-v3",
    "button-press-v3",
)
RANDOM_LAYOUT_BASE_SEED = 7919  # offsets the layout base seed away from the demonstrations' 0
SNAPSHOTS_PER_LAYOUT = 4  # frames per camera along one noisy expert trajectory
ACTION_NOISE_STD = 0.3
STEPS_BETWEEN_SNAPSHOTS = (5, 41)  # [low, high) random expert steps between two snapshots
FALLBACK_CAMERAS: tuple[str, ...] = ("corner", "gripperPOV")


def check_random_layout_tasks(tasks: Sequence[str]) -> None:
    """Raise unless `tasks` is a non-empty list of distinct, known MetaWorld tasks (did-you-mean)."""

    if not tasks:
        raise ValueError("random-layout frames need at least one task")
    for task in tasks:
        if backend_of(task) != "metaworld":
            raise ValueError(f"random-layout frames are rendered from MetaWorld tasks only; got {task!r}")
        check_task(task)  # unknown names fail with a did-you-mean
    if len(set(tasks)) != len(tasks):
        raise ValueError(f"random-layout tasks repeat a task: {tuple(tasks)}")


def resolve_cameras(requested: Sequence[str] | None, dataset_cameras: Sequence[str]) -> tuple[str, ...]:
    """The cameras to render: `requested`, else the datasets' cameras if all are MetaWorld cameras,
    else `FALLBACK_CAMERAS`."""
    # lazy: keeps 'pretrain-*/distill-* --help' free of mujoco
    from robot_dift.sim.render import METAWORLD_CAMERAS

    cams = requested
    if cams is None:
        ok = dataset_cameras and all(c in METAWORLD_CAMERAS for c in dataset_cameras)
        cams = dataset_cameras if ok else FALLBACK_CAMERAS
    bad = [c for c in cams if c not in METAWORLD_CAMERAS]
    if bad:
        raise ValueError(
            f"random-layout cameras {bad} are not MetaWorld cameras; choose from {sorted(METAWORLD_CAMERAS)}"
        )
    return tuple(cams)


def layouts_per_task(n_frames: int, n_tasks: int, n_cameras: int) -> list[int]:
    """Layouts dealt round-robin over the tasks so that about `n_frames` frames are rendered."""
    n_layouts = math.ceil(n_frames / (SNAPSHOTS_PER_LAYOUT * n_cameras))
    return [n_layouts // n_tasks + (1 if t < n_layouts % n_tasks else 0) for t in range(n_tasks)]


def held_out_layouts(count: int, val_fraction: float) -> int:
    """How many of a task's `count` layouts are held out (its last ones); none when count < 2."""
    return count - max(1, int(round((1.0 - val_fraction) * count))) if count >= 2 else 0


def render_random_layout_frames(
    tasks: Sequence[str],
    n_frames: int,
    image_size: int,
    cameras: Sequence[str],
    val_fraction: float,
    seed: int = 0,
    progress: bool = True,
) -> tuple[list[torch.Tensor], list[str], list[bool], dict]:
    """~n_frames frames (all cameras counted) from seeded random training layouts of `tasks`.

    Returns per-chunk frames (K, 3, S, S) uint8 (one chunk per layout and camera), each chunk's
    caption (the task instruction), whether it is held out (the last `val_fraction` of each task's
    layouts), and a summary of the source.
    """

    # lazy: keeps 'pretrain-*/distill-* --help' free of gymnasium/mujoco
    from robot_dift.sim.metaworld_env import MetaWorldEnv
    from robot_dift.sim.render import CameraRenderer

    per_layout = SNAPSHOTS_PER_LAYOUT * len(cameras)
    per_task = layouts_per_task(n_frames, len(tasks), len(cameras))
    n_layouts = sum(per_task)
    rng = np.random.default_rng(seed)
    chunks, captions, held = [], [], []
    n_val = 0
    bar = tqdm(total=n_layouts * per_layout, desc="random-layout frames", unit="frame", disable=not progress)
    for task, count in zip(tasks, per_task, strict=True):
        if count == 0:
            continue
        env = MetaWorldEnv(
            EnvConfig(task, cameras=tuple(cameras), image_size=image_size, split="train",
                      seed=RANDOM_LAYOUT_BASE_SEED + seed, render_images=False)
        )  # fmt: skip
        renderer = CameraRenderer(env.mujoco_model, image_size)
        n_task_val = held_out_layouts(count, val_fraction)
        try:
            for j in range(count):
                env.reset(options={"episode": j})
                shots = []
                for s in range(SNAPSHOTS_PER_LAYOUT):
                    if s:
                        for _ in range(int(rng.integers(*STEPS_BETWEEN_SNAPSHOTS))):
                            noise = rng.normal(0.0, ACTION_NOISE_STD, size=4).astype(np.float32)
                            env.step(np.clip(env.expert_action() + noise, -1.0, 1.0))
                    shots.append([renderer.render(env.mujoco_data, cam) for cam in cameras])
                is_val = j >= count - n_task_val
                for v in range(len(cameras)):
                    frames = np.stack([shot[v] for shot in shots])  # (K, S, S, 3)
                    chunks.append(torch.from_numpy(frames).permute(0, 3, 1, 2).contiguous())  # (K, 3, S, S)
                    captions.append(env.instruction)
                    held.append(is_val)
                n_val += per_layout if is_val else 0
                bar.update(per_layout)
        finally:
            renderer.close()
            env.close()
    bar.close()
    source = {
        "kind": "random-layout",
        "tasks": list(tasks),
        "cameras": list(cameras),
        "layouts": n_layouts,
        "layout_base_seed": RANDOM_LAYOUT_BASE_SEED + seed,
        "split": "train",
        "frames": n_layouts * per_layout,
        "held_out_frames": n_val,
    }
    return chunks, captions, held, source
