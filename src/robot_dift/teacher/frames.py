"""The pretraining frames: every camera of every episode of the datasets (+ random layouts), in memory.

Both CPU stand-ins (the tiny latent diffusion teacher and the ViT encoders) train on the same
`FrameSet`: frames of robomimic HDF5 files or LeRobot v3.0 folders, resized once to the square
`image_size`, every `frame_stride`-th frame of each episode, a seeded `val_fraction` of the
episodes held out (per dataset); optionally `random_layout_frames` more frames rendered from
random MetaWorld training layouts (`robot_dift.sim.random_layouts`), whose last layouts per task
are held out. Each frame's caption is its episode's instruction.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np
import torch
from tqdm import tqdm

from robot_dift.data import open_dataset
from robot_dift.data.windows import resize_frames
from robot_dift.io_utils import atomic_file
from robot_dift.sim.random_layouts import render_random_layout_frames, resolve_cameras


class FrameSelection(Protocol):
    """What decides the frames (a TeacherConfig or an encoder-pretraining config)."""

    image_size: int
    val_fraction: float
    frame_stride: int
    random_layout_frames: int
    random_layout_tasks: tuple[str, ...]
    random_layout_cameras: tuple[str, ...] | None
    seed: int


@dataclass
class FrameSet:
    """All training and held-out frames, resized once.

    frames (N, 3, S, S) uint8; caption_ids (N,) int64 into `captions`; is_val (N,) bool.
    """

    frames: torch.Tensor
    caption_ids: torch.Tensor
    is_val: torch.Tensor
    captions: list[str]
    sources: list[dict] = field(default_factory=list)

    def split(self, val: bool) -> tuple[torch.Tensor, torch.Tensor]:
        """(frames, caption_ids) of the held-out (`val`) or the training frames."""
        mask = self.is_val if val else ~self.is_val
        return self.frames[mask], self.caption_ids[mask]

    def save(self, path: str | os.PathLike) -> None:
        meta = json.dumps({"captions": self.captions, "sources": self.sources}).encode()
        with atomic_file(path) as tmp, open(tmp, "wb") as f:
            np.savez(
                f,
                frames=self.frames.numpy(),
                caption_ids=self.caption_ids.numpy(),
                is_val=self.is_val.numpy(),
                meta=np.frombuffer(meta, np.uint8),
            )

    @classmethod
    def load(cls, path: str | os.PathLike) -> FrameSet:
        with np.load(path) as z:
            meta = json.loads(z["meta"].tobytes().decode())
            return cls(
                frames=torch.from_numpy(z["frames"]),
                caption_ids=torch.from_numpy(z["caption_ids"]),
                is_val=torch.from_numpy(z["is_val"]),
                captions=meta["captions"],
                sources=meta["sources"],
            )


def held_out_indices(n: int, val_fraction: float, seed: int) -> set[int]:
    """Seeded held-out indices of n items: round(val_fraction * n), at least 1 when n >= 2."""
    if n < 2:
        return set()
    n_val = min(n - 1, max(1, int(round(val_fraction * n))))
    return set(np.random.default_rng(seed).permutation(n)[:n_val].tolist())


def collect_dataset_frames(
    datasets: Sequence[str | os.PathLike], selection: FrameSelection, progress: bool = True
) -> tuple[list[torch.Tensor], list[str], list[bool], list[dict], tuple[str, ...]]:
    """Read every camera of every episode, resized to image_size; held out by episode.

    Returns per-chunk frames (n, 3, S, S) uint8 (one chunk per episode and camera), the chunk's
    caption, whether it is held out, one summary per dataset, and the union of camera names.
    """

    size = (selection.image_size, selection.image_size)
    chunks, captions, held, sources, cameras = [], [], [], [], []
    for k, path in enumerate(datasets):
        reader = open_dataset(path)
        val = held_out_indices(reader.num_episodes, selection.val_fraction, selection.seed + k)
        n_frames = n_val = 0
        bar = tqdm(
            range(reader.num_episodes), desc=f"frames {Path(path).name}", disable=not progress, leave=False
        )
        for i in bar:
            idx = np.arange(0, reader.episode_length(i), selection.frame_stride)
            for cam in reader.camera_keys:
                frames = resize_frames(reader.read_images(i, cam, idx), size)  # (n, 3, S, S) uint8
                chunks.append(frames)
                captions.append(reader.instruction(i))
                held.append(i in val)
                n_frames += len(frames)
                n_val += len(frames) if i in val else 0
        cameras += [cam for cam in reader.camera_keys if cam not in cameras]
        sources.append(
            {
                "kind": "dataset",
                "path": str(Path(path).resolve()),
                "fingerprint": reader.fingerprint,
                "episodes": reader.num_episodes,
                "held_out_episodes": sorted(val),
                "cameras": list(reader.camera_keys),
                "frames": n_frames,
                "held_out_frames": n_val,
            }
        )
    return chunks, captions, held, sources, tuple(cameras)


def build_frame_set(
    datasets: Sequence[str | os.PathLike], selection: FrameSelection, progress: bool = True
) -> FrameSet:
    """The datasets' frames, plus `random_layout_frames` rendered ones; raises if nothing is held out."""
    chunks, chunk_captions, held, sources, cameras = collect_dataset_frames(datasets, selection, progress)
    if selection.random_layout_frames:
        cams = resolve_cameras(selection.random_layout_cameras, cameras)
        more, more_captions, more_held, source = render_random_layout_frames(
            selection.random_layout_tasks, selection.random_layout_frames, selection.image_size, cams,
            selection.val_fraction, selection.seed, progress,
        )  # fmt: skip
        chunks += more
        chunk_captions += more_captions
        held += more_held
        sources.append(source)
    captions = sorted(set(chunk_captions))
    index = {c: i for i, c in enumerate(captions)}
    frames = torch.cat(chunks)  # (N, 3, S, S) uint8
    caption_ids = torch.cat(
        [
            torch.full((len(c),), index[t], dtype=torch.int64)
            for c, t in zip(chunks, chunk_captions, strict=True)
        ]
    )
    is_val = torch.cat(
        [torch.full((len(c),), h, dtype=torch.bool) for c, h in zip(chunks, held, strict=True)]
    )
    if not is_val.any():
        raise ValueError(
            "no held-out frames: the datasets need at least 2 episodes in total (one is held out for the "
            "report), or add random_layout_frames"
        )
    if is_val.all():
        raise ValueError("every frame is held out; give more episodes or a smaller val_fraction")
    return FrameSet(frames, caption_ids, is_val, captions, sources)


def load_or_build_frame_set(
    path: Path, datasets: Sequence[str | os.PathLike], selection: FrameSelection, progress: bool = True
) -> FrameSet:
    """The frame set cached at `path` (a resumed run), else built and written there."""
    if path.is_file():
        return FrameSet.load(path)
    frame_set = build_frame_set(datasets, selection, progress)
    frame_set.save(path)
    return frame_set
