"""The frames a latent encoder is distilled on: every camera of every episode (+ random layouts).

    frames = collect_frames(["demos.hdf5"], image_size=64, random_frames=3000)
    frames.images      # (N, 3, S, S) uint8
    frames.held_out    # (N,) bool: whole episodes (datasets) / whole layouts (random frames)

Held-out frames never train the encoder; the report's latent error is measured on them. The set is
written once to `<out>/frames.safetensors` (+ `frames.json`: where each part came from), so a
resumed run reads exactly the same frames, and its fingerprint keys the run's checkpoints.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

FRAMES_FILE = "frames.safetensors"
FRAMES_RECORD = "frames.json"


@dataclass
class FrameSet:
    images: torch.Tensor  # (N, 3, S, S) uint8
    held_out: torch.Tensor  # (N,) bool
    sources: list[dict] = field(default_factory=list)

    def __post_init__(self):
        if self.images.ndim != 4 or self.images.shape[1] != 3 or self.images.dtype != torch.uint8:
            raise ValueError(
                f"images must be (N, 3, S, S) uint8; got {tuple(self.images.shape)} {self.images.dtype}"
            )
        if self.held_out.shape != self.images.shape[:1]:
            raise ValueError(f"held_out {tuple(self.held_out.shape)} must be (N,) = ({len(self.images)},)")

    @property
    def train_indices(self) -> np.ndarray:
        return torch.nonzero(~self.held_out).flatten().numpy()

    @property
    def val_indices(self) -> np.ndarray:
        return torch.nonzero(self.held_out).flatten().numpy()

    @property
    def fingerprint(self) -> str:
        h = hashlib.blake2b(digest_size=16)
        h.update(self.images.contiguous().numpy().tobytes())
        h.update(self.held_out.numpy().tobytes())
        return h.hexdigest()

    def save(self, out: Path) -> None:
        from safetensors.torch import save_file

        from robot_dift.io_utils import write_json_atomic

        tmp = out / f".{FRAMES_FILE}.tmp{os.getpid()}"
        save_file({"images": self.images.contiguous(), "held_out": self.held_out}, str(tmp))
        os.replace(tmp, out / FRAMES_FILE)
        write_json_atomic(out / FRAMES_RECORD, {"sources": self.sources, "fingerprint": self.fingerprint})

    @classmethod
    def load(cls, out: Path) -> FrameSet | None:
        if not (out / FRAMES_FILE).is_file() or not (out / FRAMES_RECORD).is_file():
            return None
        from safetensors.torch import load_file

        data = load_file(str(out / FRAMES_FILE))
        record = json.loads((out / FRAMES_RECORD).read_text())
        return cls(data["images"], data["held_out"], record["sources"])


def held_out_episodes(n: int, val_fraction: float, seed: int) -> set[int]:
    """Seeded held-out indices of n items: round(val_fraction * n), at least 1 when n >= 2."""
    if n < 2 or val_fraction <= 0:
        return set()
    n_val = min(n - 1, max(1, int(round(val_fraction * n))))
    return set(np.random.default_rng(seed).permutation(n)[:n_val].tolist())


def dataset_frames(
    paths: Sequence[str | os.PathLike], image_size: int, val_fraction: float, seed: int, stride: int = 1
) -> tuple[list[torch.Tensor], list[bool], list[dict]]:
    """Every `stride`-th frame of every camera of every episode, resized; held out by episode."""
    from robot_dift.data import open_dataset
    from robot_dift.data.windows import resize_frames

    chunks, held, sources = [], [], []
    for k, path in enumerate(paths):
        reader = open_dataset(path)
        val = held_out_episodes(reader.num_episodes, val_fraction, seed + k)
        n = 0
        for i in range(reader.num_episodes):
            idx = np.arange(0, reader.episode_length(i), stride)
            for cam in reader.camera_keys:
                chunks.append(resize_frames(reader.read_images(i, cam, idx), (image_size, image_size)))
                held.append(i in val)
                n += len(idx)
        sources.append(
            {
                "kind": "dataset",
                "path": str(Path(path).resolve()),
                "fingerprint": reader.fingerprint,
                "episodes": reader.num_episodes,
                "held_out_episodes": sorted(val),
                "frames": n,
            }
        )
    return chunks, held, sources


def collect_frames(
    paths: Sequence[str | os.PathLike],
    image_size: int,
    random_frames: int = 0,
    random_tasks: Sequence[str] | None = None,
    cameras: Sequence[str] = ("corner", "gripperPOV"),
    val_fraction: float = 0.1,
    seed: int = 0,
    stride: int = 1,
    progress: bool = True,
) -> FrameSet:
    """The datasets' frames and ~`random_frames` frames of seeded random MetaWorld training layouts
    (rendered along noisy scripted-expert trajectories, as the tiny teacher's pretraining does)."""
    chunks, held, sources = dataset_frames(paths, image_size, val_fraction, seed, stride)
    if random_frames:
        from robot_dift.train.teacher_pretrain import DEFAULT_RANDOM_LAYOUT_TASKS, render_random_layout_frames

        more, _, more_held, source = render_random_layout_frames(
            tuple(random_tasks or DEFAULT_RANDOM_LAYOUT_TASKS),
            random_frames,
            image_size,
            tuple(cameras),
            val_fraction,
            seed,
            progress,
        )
        chunks += more
        held += more_held
        sources.append(source)
    if not chunks:
        raise ValueError(
            "no frames: give --data (robomimic HDF5 / LeRobot datasets) and/or --random-frames N"
        )
    images = torch.cat(chunks)  # (N, 3, S, S) uint8
    held_out = torch.cat(
        [torch.full((len(c),), h, dtype=torch.bool) for c, h in zip(chunks, held, strict=True)]
    )
    if held_out.all() or not held_out.any():
        raise ValueError(
            f"{int(held_out.sum())} of {len(held_out)} frames are held out: need at least 2 episodes (or "
            "random layouts) so that some frames train and some measure the error"
        )
    return FrameSet(images, held_out, sources)
