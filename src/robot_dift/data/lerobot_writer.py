"""Write episodes as a LeRobot dataset v3.0 directory (parquet + real MP4); layout in `lerobot_format`.

For example, to convert our HDF5 demonstrations:

    from robot_dift.data import open_dataset, episodes_from_reader, write_lerobot_v3
    reader = open_dataset("demos.hdf5")
    write_lerobot_v3("demos_lerobot", episodes_from_reader(reader), fps=20)

The output passes `lerobot-doctor check` (docs/facts.md section 8). pyarrow and PyAV are imported
inside the functions that need them (see `lerobot_reader`).
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Sequence
from fractions import Fraction
from pathlib import Path

import numpy as np

from robot_dift.data.base import Episode
from robot_dift.data.lerobot_format import (
    CODEBASE_VERSION,
    DEFAULT_DATA_PATH,
    DEFAULT_VIDEO_PATH,
    EPISODES_PATH,
    IMAGE_KEY_PREFIX,
)
from robot_dift.io_utils import atomic_dir


def _pick_codec(codec: str) -> str:
    import av  # lazy: heavy dependency (PyAV)

    if codec != "auto":
        if codec not in av.codecs_available:
            raise ValueError(f"codec {codec!r} is not in this PyAV build; try 'libx264', 'mpeg4' or 'auto'")
        return codec
    for name in ("libx264", "mpeg4"):
        if name in av.codecs_available:
            return name
    raise RuntimeError("this PyAV build has neither libx264 nor mpeg4 to encode MP4 video")


class _VideoFile:
    """One MP4 being written: frames appended with consecutive pts at 1/fps."""

    def __init__(self, path: Path, fps: int, h: int, w: int, codec: str, crf: int, gop: int, pix_fmt: str):
        import av  # lazy: heavy dependency (PyAV)

        path.parent.mkdir(parents=True, exist_ok=True)
        self.container = av.open(str(path), "w")
        options = {"g": str(gop), "bf": "0"}  # no B-frames: decode order = presentation order
        if codec == "mpeg4":
            options |= {"flags": "+qscale", "global_quality": str(2 * 118)}  # mpeg4 has no crf: q=2
        else:
            options["crf"] = str(crf)
        self.stream = self.container.add_stream(codec, rate=fps, options=options)
        self.stream.width, self.stream.height, self.stream.pix_fmt = w, h, pix_fmt
        self.stream.time_base = Fraction(1, fps)
        self.frames = 0

    def append(self, frames: np.ndarray) -> None:
        import av  # lazy: heavy dependency (PyAV)

        for img in frames:  # (h, w, 3)
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")
            frame.pts = self.frames
            self.frames += 1
            for packet in self.stream.encode(frame):
                self.container.mux(packet)

    def close(self) -> None:
        for packet in self.stream.encode():
            self.container.mux(packet)
        self.container.close()


def _feature_stats(x: np.ndarray) -> dict[str, list]:
    x = x.astype(np.float64)
    return {
        "min": x.min(0).tolist(),
        "max": x.max(0).tolist(),
        "mean": x.mean(0).tolist(),
        "std": x.std(0).tolist(),
        "count": [int(len(x))],
    }


class _V3Writer:
    """The state of one `write_lerobot_v3` call: the episodes seen so far, the open data / video
    files, and the running statistics; `add` takes one episode, `finish` writes the metadata."""

    def __init__(
        self,
        tmp: Path,
        fps: int,
        codec: str,
        crf: int,
        gop: int,
        pix_fmt: str,
        episodes_per_file: int | None,
        chunks_size: int,
    ):
        self.tmp, self.fps, self.codec, self.crf, self.gop, self.pix_fmt = tmp, fps, codec, crf, gop, pix_fmt
        self.episodes_per_file, self.chunks_size = episodes_per_file, chunks_size
        self.cameras: list[str] | None = None
        self.shapes: dict[str, tuple[int, int]] = {}
        self.action_dim: int | None = None
        self.state_dim: int | None = None
        self.tasks: dict[str, int] = {}
        self.episode_rows: list[dict] = []
        self.all_actions: list[np.ndarray] = []
        self.all_states: list[np.ndarray] = []
        self.image_sums: dict[str, np.ndarray] = {}
        self.image_sq: dict[str, np.ndarray] = {}
        self.image_min: dict[str, np.ndarray] = {}
        self.image_max: dict[str, np.ndarray] = {}
        self.file_number = self.file_episodes = 0
        self.file_rows: dict[str, list] = {}
        self.videos: dict[str, _VideoFile] = {}
        self.global_index = 0

    def location(self, n: int) -> tuple[int, int]:
        return n // self.chunks_size, n % self.chunks_size

    # -- episodes ---------------------------------------------------------------------------------
    def _check(self, ep: Episode) -> None:
        """The first episode fixes cameras, frame sizes and dims; every later one must match."""
        if self.cameras is None:
            self.cameras = list(ep.images)
            self.action_dim = ep.actions.shape[1]
            self.state_dim = ep.state.shape[1] if ep.state is not None else None
            for cam in self.cameras:
                h, w = ep.images[cam].shape[1:3]
                if self.pix_fmt == "yuv420p" and (h % 2 or w % 2):
                    raise ValueError(f"camera {cam!r}: {h}x{w} frames; yuv420p video needs even sides")
                self.shapes[cam] = (h, w)
        n, state_dim = len(self.episode_rows), self.state_dim
        if list(ep.images) != self.cameras:
            raise ValueError(f"episode {n}: cameras {list(ep.images)}, expected {self.cameras}")
        if ep.actions.shape[1] != self.action_dim:
            raise ValueError(f"episode {n}: action dim {ep.actions.shape[1]}, expected {self.action_dim}")
        if (ep.state is None) != (state_dim is None) or (
            ep.state is not None and ep.state.shape[1] != state_dim
        ):
            raise ValueError(
                f"episode {n}: state {None if ep.state is None else ep.state.shape}, expected dim {state_dim}"
            )
        for cam in self.cameras:
            if ep.images[cam].shape[1:3] != self.shapes[cam]:
                raise ValueError(
                    f"episode {n}: camera {cam!r} frames {ep.images[cam].shape[1:3]}, expected {self.shapes[cam]}"
                )

    def add(self, ep: Episode) -> None:
        self._check(ep)
        if self.episodes_per_file is not None and self.file_episodes == self.episodes_per_file:
            self.flush_file()
            self.file_number += 1
            self.file_episodes = 0
        n, T, start_index = len(self.episode_rows), ep.length, self.global_index
        task_index = self.tasks.setdefault(ep.instruction, len(self.tasks))
        chunk, fidx = self.location(self.file_number)
        row = {
            "episode_index": n,
            "tasks": [ep.instruction],
            "length": T,
            "data/chunk_index": chunk,
            "data/file_index": fidx,
            "dataset_from_index": start_index,
            "dataset_to_index": start_index + T,
        }
        for cam in self.cameras:
            row |= self._add_video(cam, ep.images[cam], chunk, fidx)
        row["meta/episodes/chunk_index"] = 0
        row["meta/episodes/file_index"] = 0
        for stat, value in _feature_stats(ep.actions).items():
            row[f"stats/action/{stat}"] = value
        if ep.state is not None:
            for stat, value in _feature_stats(ep.state).items():
                row[f"stats/observation.state/{stat}"] = value
        self.episode_rows.append(row)
        rows = self.file_rows
        rows.setdefault("index", []).extend(range(start_index, start_index + T))
        rows.setdefault("episode_index", []).extend([n] * T)
        rows.setdefault("frame_index", []).extend(range(T))
        rows.setdefault("timestamp", []).extend((np.arange(T) / self.fps).tolist())
        rows.setdefault("task_index", []).extend([task_index] * T)
        rows.setdefault("action", []).append(ep.actions)
        if ep.state is not None:
            rows.setdefault("state", []).append(ep.state)
            self.all_states.append(ep.state)
        self.all_actions.append(ep.actions)
        self.global_index += T
        self.file_episodes += 1

    def _add_video(self, cam: str, frames: np.ndarray, chunk: int, fidx: int) -> dict:
        """Append one episode's frames (T, h, w, 3) to the camera's open MP4; its episode-row fields."""
        key = IMAGE_KEY_PREFIX + cam
        if cam not in self.videos:
            path = self.tmp / DEFAULT_VIDEO_PATH.format(video_key=key, chunk_index=chunk, file_index=fidx)
            self.videos[cam] = _VideoFile(
                path, self.fps, *self.shapes[cam], self.codec, self.crf, self.gop, self.pix_fmt
            )
        start = self.videos[cam].frames / self.fps
        self.videos[cam].append(frames)
        px = frames.reshape(-1, 3).astype(np.float64) / 255.0  # (T*h*w, 3)
        self.image_sums[cam] = self.image_sums.get(cam, 0) + px.sum(0)
        self.image_sq[cam] = self.image_sq.get(cam, 0) + (px**2).sum(0)
        self.image_min[cam] = np.minimum(self.image_min.get(cam, np.ones(3)), px.min(0))
        self.image_max[cam] = np.maximum(self.image_max.get(cam, np.zeros(3)), px.max(0))
        return {
            f"videos/{key}/chunk_index": chunk,
            f"videos/{key}/file_index": fidx,
            f"videos/{key}/from_timestamp": start,
            f"videos/{key}/to_timestamp": start + len(frames) / self.fps,
        }

    def flush_file(self) -> None:
        """Write the open data file's rows as parquet and close its videos."""
        import pyarrow as pa  # lazy: heavy dependency (pyarrow)
        import pyarrow.parquet as pq  # lazy: heavy dependency (pyarrow)

        rows = self.file_rows
        if not rows.get("index"):
            return
        chunk, fidx = self.location(self.file_number)
        columns = {
            "index": pa.array(rows["index"], pa.int64()),
            "episode_index": pa.array(rows["episode_index"], pa.int64()),
            "frame_index": pa.array(rows["frame_index"], pa.int64()),
            "timestamp": pa.array(rows["timestamp"], pa.float32()),
            "task_index": pa.array(rows["task_index"], pa.int64()),
        }
        acts = np.concatenate(rows["action"]).astype(np.float32)  # (N, Da)
        columns["action"] = pa.FixedSizeListArray.from_arrays(pa.array(acts.reshape(-1)), self.action_dim)
        if self.state_dim is not None:
            st = np.concatenate(rows["state"]).astype(np.float32)  # (N, Ds)
            columns["observation.state"] = pa.FixedSizeListArray.from_arrays(
                pa.array(st.reshape(-1)), self.state_dim
            )
        path = self.tmp / DEFAULT_DATA_PATH.format(chunk_index=chunk, file_index=fidx)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table(columns), path)
        for video in self.videos.values():
            video.close()
        self.file_rows, self.videos = {}, {}

    def abort(self) -> None:
        for video in self.videos.values():
            try:
                video.container.close()
            except Exception:
                pass

    # -- metadata ---------------------------------------------------------------------------------
    def finish(self, robot_type, action_names, state_names) -> dict:
        """Flush the last file; write meta/episodes, tasks, info.json and stats.json; return the info."""
        import pyarrow as pa  # lazy: heavy dependency (pyarrow)
        import pyarrow.parquet as pq  # lazy: heavy dependency (pyarrow)

        if not self.episode_rows:
            raise ValueError("write_lerobot_v3: no episodes given")
        self.flush_file()
        ep_path = self.tmp / EPISODES_PATH.format(chunk_index=0, file_index=0)
        ep_path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_pylist(self.episode_rows), ep_path)
        _write_tasks(self.tmp / "meta" / "tasks.parquet", self.tasks)
        info = {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": robot_type,
            "total_episodes": len(self.episode_rows),
            "total_frames": self.global_index,
            "total_tasks": len(self.tasks),
            "chunks_size": self.chunks_size,
            "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 500,
            "fps": self.fps,
            "splits": {"train": f"0:{len(self.episode_rows)}"},
            "data_path": DEFAULT_DATA_PATH,
            "video_path": DEFAULT_VIDEO_PATH,
            "features": self._features(action_names, state_names),
        }
        (self.tmp / "meta" / "info.json").write_text(json.dumps(info, indent=4))
        (self.tmp / "meta" / "stats.json").write_text(json.dumps(self._stats(), indent=4))
        return info

    def _features(self, action_names, state_names) -> dict[str, dict]:
        import av  # lazy: heavy dependency (PyAV)

        features: dict[str, dict] = {}
        for cam in self.cameras:
            h, w = self.shapes[cam]
            features[IMAGE_KEY_PREFIX + cam] = {
                "dtype": "video",
                "shape": [h, w, 3],
                "names": ["height", "width", "channels"],
                "info": {
                    "video.height": h,
                    "video.width": w,
                    "video.codec": av.codec.Codec(self.codec, "w").canonical_name,  # h264, av1, mpeg4
                    "video.pix_fmt": self.pix_fmt,
                    "video.is_depth_map": False,
                    "video.fps": self.fps,
                    "video.channels": 3,
                    "has_audio": False,
                },
            }
        features["action"] = {
            "dtype": "float32",
            "shape": [self.action_dim],
            "names": list(action_names) if action_names else None,
        }
        if self.state_dim is not None:
            features["observation.state"] = {
                "dtype": "float32",
                "shape": [self.state_dim],
                "names": list(state_names) if state_names else None,
            }
        for name, dtype in (
            ("timestamp", "float32"),
            ("frame_index", "int64"),
            ("episode_index", "int64"),
            ("index", "int64"),
            ("task_index", "int64"),
        ):
            features[name] = {"dtype": dtype, "shape": [1], "names": None}
        return features

    def _stats(self) -> dict[str, dict]:
        total = self.global_index
        stats = {"action": _feature_stats(np.concatenate(self.all_actions))}
        if self.all_states:
            stats["observation.state"] = _feature_stats(np.concatenate(self.all_states))
        for cam in self.cameras:
            n_px = total * self.shapes[cam][0] * self.shapes[cam][1]
            mean = self.image_sums[cam] / n_px
            std = np.sqrt(np.maximum(self.image_sq[cam] / n_px - mean**2, 0.0))
            stats[IMAGE_KEY_PREFIX + cam] = {
                "min": self.image_min[cam].reshape(3, 1, 1).tolist(),
                "max": self.image_max[cam].reshape(3, 1, 1).tolist(),
                "mean": mean.reshape(3, 1, 1).tolist(),
                "std": std.reshape(3, 1, 1).tolist(),
                "count": [total],
            }
        return stats


def write_lerobot_v3(
    root: str | os.PathLike,
    episodes: Iterable[Episode],
    fps: int,
    *,
    codec: str = "auto",
    crf: int = 18,
    gop: int = 2,
    pix_fmt: str = "yuv420p",
    episodes_per_file: int | None = None,
    chunks_size: int = 1000,
    robot_type: str | None = None,
    action_names: Sequence[str] | None = None,
    state_names: Sequence[str] | None = None,
    overwrite: bool = False,
) -> dict:
    """Write episodes as a LeRobot v3.0 dataset directory; returns its info.json content.

    Episodes are written to data / video files of `episodes_per_file` episodes each (None: one
    file), `chunks_size` files per chunk directory, cameras as `observation.images.<camera>`
    video features (real MP4: libx264 when PyAV has it, else mpeg4; LeRobot's own default is
    "libsvtav1" with crf 30; `gop` frames between keyframes, LeRobot uses 2 for fast random
    access), state as `observation.state`.
    The directory is assembled next to `root` and renamed into place when complete.
    """
    if not isinstance(fps, int) or fps <= 0:
        raise ValueError(f"fps must be a positive int, got {fps!r}")
    if episodes_per_file is not None and episodes_per_file < 1:
        raise ValueError(f"episodes_per_file must be >= 1 or None, got {episodes_per_file}")
    if chunks_size < 1:
        raise ValueError(f"chunks_size must be >= 1, got {chunks_size}")
    root = Path(root)
    if root.exists() and not overwrite:
        raise FileExistsError(f"{root} exists; pass overwrite=True to replace it")
    codec = _pick_codec(codec)
    with atomic_dir(root) as tmp:  # assembled next to `root`, renamed into place when complete
        writer = _V3Writer(tmp, fps, codec, crf, gop, pix_fmt, episodes_per_file, chunks_size)
        try:
            for ep in episodes:
                writer.add(ep)
            return writer.finish(robot_type, action_names, state_names)
        except BaseException:
            writer.abort()
            raise


def _write_tasks(path: Path, tasks: dict[str, int]) -> None:
    """tasks.parquet as pandas writes it (index "task", column "task_index"), so LeRobot reads it."""
    # lazy: heavy dependency (pyarrow)
    import pyarrow as pa
    import pyarrow.parquet as pq

    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [
            {
                "name": None,
                "field_name": None,
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": {"encoding": "UTF-8"},
            }
        ],
        "columns": [
            {
                "name": "task_index",
                "field_name": "task_index",
                "pandas_type": "int64",
                "numpy_type": "int64",
                "metadata": None,
            },
            {
                "name": "task",
                "field_name": "task",
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": None,
            },
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.0",
    }
    table = pa.table(
        {"task_index": pa.array(list(tasks.values()), pa.int64()), "task": pa.array(list(tasks), pa.string())}
    ).replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path)
