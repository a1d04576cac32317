"""One reader interface over demonstration datasets, whatever their file format.

A reader exposes a dataset as numbered episodes (0 .. num_episodes-1, in the reader's order) with
per-frame actions, optional proprioceptive state, RGB frames from named cameras and one language
instruction per episode. Everything above it (windowing, statistics, caches, converters) only
talks to this interface, so a new format costs one reader.

Formats:
    robomimic HDF5 (ours, LIBERO, RoboCasa)  -> `robot_dift.data.hdf5.RobomimicHDF5Reader`
    LeRobot v3.0 (parquet + MP4)             -> `robot_dift.data.lerobot_reader.LeRobotV3Reader`

`robot_dift.data.registry.open_dataset(path)` picks the reader from what the path is; this
module knows none of its subclasses.
"""

from __future__ import annotations

import abc
import hashlib
import json
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

FlipMode = Literal["none", "vertical", "rotate180"]
FLIP_MODES: tuple[str, ...] = ("none", "vertical", "rotate180")


class DatasetFormatError(ValueError):
    """A dataset file is corrupt, truncated, or does not have the layout the reader expects.

    The message names the file, the key (HDF5 path, parquet column, JSON field) and what was expected.
    """


def file_fingerprint(path: str | os.PathLike) -> str:
    """`resolved-path:size:mtime_ns` - changes whenever the file is rewritten."""
    p = Path(path).resolve()
    st = p.stat()
    return f"{p}:{st.st_size}:{st.st_mtime_ns}"


def hash_json(obj: object, length: int = 16) -> str:
    """Short stable hash of a JSON-serialisable object (keys sorted)."""
    blob = json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:length]


def apply_flip(frames: np.ndarray, flip: str) -> np.ndarray:
    """Flip (n, h, w, 3) frames: "none", "vertical" (rows) or "rotate180" (rows and columns)."""
    if flip == "none":
        return frames
    if flip == "vertical":
        return np.ascontiguousarray(frames[:, ::-1])
    if flip == "rotate180":
        return np.ascontiguousarray(frames[:, ::-1, ::-1])
    raise ValueError(f"flip={flip!r}; expected one of {FLIP_MODES}")


def as_frame_indices(frame_indices: Sequence[int] | np.ndarray | None, length: int, where: str) -> np.ndarray:
    """Validate frame indices against an episode of `length` frames; None means all of them.

    Returns an int64 array (n,). Indices must lie in [0, length); negative indices are rejected
    rather than wrapped, so an off-by-one in a caller fails loudly.
    """
    if frame_indices is None:
        return np.arange(length, dtype=np.int64)
    idx = np.asarray(frame_indices)
    if idx.ndim != 1 or not np.issubdtype(idx.dtype, np.integer):
        raise ValueError(
            f"{where}: frame indices must be a 1-D integer sequence, got {idx.dtype} {idx.shape}"
        )
    if idx.size and (idx.min() < 0 or idx.max() >= length):
        raise IndexError(
            f"{where}: frame indices {idx.tolist()} out of range for an episode of {length} frames"
        )
    return idx.astype(np.int64)


class EpisodeReader(abc.ABC):
    """Read-only access to a demonstration dataset, episode by episode.

    Shapes: T = episode length, Da = action dim, Ds = state dim, n = number of requested frames,
    h, w = the camera's native image size. Images are RGB, row 0 at the top of the picture.

    Readers are picklable (file handles are reopened lazily in each process), so they can sit
    inside a torch Dataset used by DataLoader worker processes.
    """

    @property
    @abc.abstractmethod
    def num_episodes(self) -> int: ...

    @abc.abstractmethod
    def episode_length(self, i: int) -> int: ...

    @property
    @abc.abstractmethod
    def camera_keys(self) -> tuple[str, ...]:
        """Camera names, in the reader's order (what `read_images` accepts)."""

    @property
    @abc.abstractmethod
    def action_dim(self) -> int: ...

    @property
    @abc.abstractmethod
    def state_dim(self) -> int | None:
        """Ds, or None when the reader was opened without proprioceptive state."""

    @abc.abstractmethod
    def instruction(self, i: int) -> str: ...

    @abc.abstractmethod
    def read_actions(self, i: int) -> np.ndarray:
        """(T, Da) float32 actions of episode i."""

    @abc.abstractmethod
    def read_state(self, i: int) -> np.ndarray:
        """(T, Ds) float32 proprioceptive state of episode i; raises if `state_dim` is None."""

    @abc.abstractmethod
    def read_images(
        self, i: int, camera: str, frame_indices: Sequence[int] | np.ndarray | None = None
    ) -> np.ndarray:
        """(n, h, w, 3) uint8 frames of one camera; `frame_indices` None = all T frames.

        Indices may repeat and need not be sorted; the result follows their order.
        """

    @abc.abstractmethod
    def image_shape(self, camera: str) -> tuple[int, int]:
        """(h, w) of the camera's stored frames."""

    @property
    @abc.abstractmethod
    def fingerprint(self) -> str:
        """Cheap identifier of the file content and of the reader options that change what it returns.

        Used as part of cache keys: a rewritten file, another filter key, another camera mapping or
        another image flip gives another fingerprint.
        """

    @property
    def path(self) -> Path:
        """The file or directory the reader reads."""
        raise NotImplementedError

    def precomputed_stats(self) -> dict[str, dict[str, np.ndarray]] | None:
        """Statistics shipped with the dataset for exactly the episodes this reader exposes, or None.

        Keys "action" / "state", each with "min", "max", "mean", "std" (float64 arrays of the
        feature dim) and "count". The default is None (compute them, `robot_dift.data.stats`).
        """
        return None

    # -- helpers shared by all readers ------------------------------------------------------

    def check_episode(self, i: int) -> int:
        if not isinstance(i, int | np.integer) or isinstance(i, bool):
            raise TypeError(f"episode index must be an int, got {type(i).__name__} {i!r}")
        if not 0 <= i < self.num_episodes:
            raise IndexError(f"episode {i} out of range: {self.path} has {self.num_episodes} episodes")
        return int(i)

    def check_camera(self, camera: str) -> str:
        if camera not in self.camera_keys:
            raise KeyError(f"unknown camera {camera!r} in {self.path}; cameras are {list(self.camera_keys)}")
        return camera

    @property
    def total_frames(self) -> int:
        return sum(self.episode_length(i) for i in range(self.num_episodes))

    def describe(self) -> dict:
        """A JSON-serialisable summary (for logs and `config.json` next to checkpoints)."""
        return {
            "reader": type(self).__name__,
            "path": str(self.path),
            "num_episodes": self.num_episodes,
            "total_frames": self.total_frames,
            "cameras": {c: list(self.image_shape(c)) for c in self.camera_keys},
            "action_dim": self.action_dim,
            "state_dim": self.state_dim,
            "fingerprint": self.fingerprint,
        }

    def read_episode(self, i: int, cameras: Sequence[str] | None = None) -> Episode:
        cams = tuple(self.camera_keys if cameras is None else cameras)
        return Episode(
            actions=self.read_actions(i),
            images={c: self.read_images(i, c) for c in cams},
            instruction=self.instruction(i),
            state=self.read_state(i) if self.state_dim is not None else None,
        )


@dataclass
class Episode:
    """One whole demonstration in memory (what the writers take and `read_episode` returns).

    actions: (T, Da) float32; images: camera -> (T, h, w, 3) uint8; state: (T, Ds) float32 or None.
    """

    actions: np.ndarray
    images: dict[str, np.ndarray]
    instruction: str
    state: np.ndarray | None = None
    metadata: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.actions = np.asarray(self.actions, dtype=np.float32)
        if self.actions.ndim != 2 or len(self.actions) == 0:
            raise ValueError(f"Episode.actions must be (T, Da) with T >= 1, got shape {self.actions.shape}")
        T = len(self.actions)
        if not self.images:
            raise ValueError("Episode.images is empty: at least one camera is needed")
        for cam, frames in self.images.items():
            if not isinstance(frames, np.ndarray) or frames.dtype != np.uint8:
                raise ValueError(f"Episode.images[{cam!r}] must be a uint8 numpy array, got {type(frames)}")
            if frames.ndim != 4 or frames.shape[0] != T or frames.shape[3] != 3:
                raise ValueError(f"Episode.images[{cam!r}] must be ({T}, h, w, 3), got {frames.shape}")
        if self.state is not None:
            self.state = np.asarray(self.state, dtype=np.float32)
            if self.state.ndim != 2 or len(self.state) != T:
                raise ValueError(f"Episode.state must be ({T}, Ds), got {self.state.shape}")
        if not isinstance(self.instruction, str):
            raise ValueError(f"Episode.instruction must be a str, got {type(self.instruction).__name__}")

    @property
    def length(self) -> int:
        return len(self.actions)


def episodes_from_reader(reader: EpisodeReader, cameras: Sequence[str] | None = None) -> Iterator[Episode]:
    """Stream a reader's episodes (e.g. into `write_lerobot_v3` to convert HDF5 demos to LeRobot)."""
    for i in range(reader.num_episodes):
        yield reader.read_episode(i, cameras)
