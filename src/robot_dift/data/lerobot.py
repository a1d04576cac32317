"""LeRobot dataset v3.0 (parquet + MP4), read and written directly with pyarrow and PyAV.

The `lerobot` package needs Python >= 3.12 and pins an old torch (FACTS.md section 4), so the
format is read here without it. Layout of a v3.0 dataset root:

    meta/info.json                      codebase_version "v3.0", fps, features, chunks_size,
                                        data_path / video_path templates
    meta/stats.json                     per feature: min, max, mean, std, count (over all episodes)
    meta/tasks.parquet                  task string (pandas index "task") -> task_index
    meta/episodes/chunk-XXX/file-XXX.parquet
                                        one row per episode: episode_index, tasks, length,
                                        dataset_from_index / dataset_to_index, data/chunk_index,
                                        data/file_index, videos/<key>/{chunk_index, file_index,
                                        from_timestamp, to_timestamp}, stats/<feature>/<stat>
    data/chunk-XXX/file-XXX.parquet     one row per frame: index, episode_index, frame_index,
                                        timestamp, task_index, action, observation.state, ...
    videos/<key>/chunk-XXX/file-XXX.mp4 many episodes back to back; frame f of an episode is at
                                        from_timestamp + f / fps

DROID 1.0.1 and LIBERO are published in this format. `write_lerobot_v3` writes it (real MP4
encoding), e.g. to convert our HDF5 demonstrations:

    from robot_dift.data import open_dataset, episodes_from_reader, write_lerobot_v3
    reader = open_dataset("demos.hdf5")
    write_lerobot_v3("demos_lerobot", episodes_from_reader(reader), fps=20)
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Iterable, Mapping, Sequence
from fractions import Fraction
from pathlib import Path
from typing import Literal

import numpy as np

from robot_dift.data.base import (
    FLIP_MODES,
    DatasetFormatError,
    Episode,
    EpisodeReader,
    FlipMode,
    apply_flip,
    as_frame_indices,
    file_fingerprint,
    hash_json,
)

CODEBASE_VERSION = "v3.0"
DEFAULT_DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
DEFAULT_VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
IMAGE_KEY_PREFIX = "observation.images."
VISUAL_DTYPES = ("video", "image")
_EPISODE_COLUMNS = (
    "episode_index",
    "length",
    "dataset_from_index",
    "dataset_to_index",
    "data/chunk_index",
    "data/file_index",
)
_VIDEO_COLUMNS = ("chunk_index", "file_index", "from_timestamp", "to_timestamp")


def _list_column_to_numpy(column, dim: int, n: int, where: str) -> np.ndarray:
    """A (fixed-size) list column of n rows -> (n, dim) numpy."""
    import pyarrow as pa

    arr = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    if (
        pa.types.is_fixed_size_list(arr.type)
        or pa.types.is_list(arr.type)
        or pa.types.is_large_list(arr.type)
    ):
        flat = arr.flatten().to_numpy(zero_copy_only=False)
    elif dim == 1 and (pa.types.is_floating(arr.type) or pa.types.is_integer(arr.type)):
        flat = arr.to_numpy(zero_copy_only=False)
    else:
        raise DatasetFormatError(f"{where}: expected a list column of length {dim}, got type {arr.type}")
    if flat.size != n * dim:
        raise DatasetFormatError(
            f"{where}: expected {n} rows of {dim} values, got {flat.size} values in total"
        )
    return flat.reshape(n, dim)


def decode_video_frames(
    path: str | os.PathLike, timestamps: Sequence[float] | np.ndarray, tolerance_s: float
) -> np.ndarray:
    """(n, h, w, 3) uint8 RGB frames at `timestamps` (seconds) of an MP4, in the order given.

    Seeks once to the keyframe before the earliest timestamp and decodes forward; each requested
    time must be matched by a decoded frame within `tolerance_s`, else DatasetFormatError.
    """
    import av

    ts = np.asarray(timestamps, dtype=np.float64)
    query, inverse = np.unique(ts, return_inverse=True)
    found: list[np.ndarray | None] = [None] * len(query)
    p = 0
    last_t = None
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            stream.thread_type = "AUTO"
            container.seek(
                max(0, int((query[0] - 1.0 / 1000) / stream.time_base)), stream=stream, backward=True
            )
            for frame in container.decode(stream):
                if frame.pts is None:
                    continue
                t = float(frame.pts * stream.time_base)
                last_t = t
                if p < len(query) and query[p] < t - tolerance_s:
                    raise DatasetFormatError(
                        f"{path}: no frame at t={query[p]:.4f}s (within {tolerance_s}s); next decoded frame at {t:.4f}s"
                    )
                if p < len(query) and abs(query[p] - t) <= tolerance_s:
                    found[p] = frame.to_ndarray(format="rgb24")
                    p += 1
                if p == len(query):
                    break
    except av.error.FFmpegError as err:
        raise DatasetFormatError(f"{path}: cannot decode video (corrupt or truncated MP4?): {err}") from err
    if p < len(query):
        raise DatasetFormatError(
            f"{path}: video ends (last frame at {last_t}s) before t={query[p]:.4f}s; "
            f"{len(query) - p} of {len(query)} requested frames missing"
        )
    return np.stack(found)[inverse]  # (n, h, w, 3)


class LeRobotV3Reader(EpisodeReader):
    """Episodes of a LeRobot v3.0 dataset directory.

    Args:
        root: the dataset directory (holding meta/info.json).
        cameras: visual features to read ("video" or "image" dtype). None: all of them, named by
            their key without the "observation.images." prefix. A sequence: feature keys or those
            short names. A mapping: camera name -> feature key.
        action_key: the action feature.
        state_key: the state feature; "auto" = "observation.state" when present; None = no state.
        episodes: episode_index values to read (e.g. a subset of DROID); None = all.
        instruction: override the instruction of every episode.
        flip: "none", "vertical" or "rotate180", applied to every decoded frame (to match the
            orientation the policy sees in closed loop; see `robot_dift.data.hdf5` on LIBERO).
        tolerance_s: how far a decoded frame's timestamp may be from the requested one (LeRobot's
            default is 1e-4 s).
    """

    def __init__(
        self,
        root: str | os.PathLike,
        cameras: Sequence[str] | Mapping[str, str] | None = None,
        action_key: str = "action",
        state_key: str | Literal["auto"] | None = "auto",
        episodes: Sequence[int] | None = None,
        instruction: str | None = None,
        flip: FlipMode = "none",
        tolerance_s: float = 1e-4,
    ) -> None:
        self._root = Path(root)
        if tolerance_s <= 0:
            raise ValueError(f"tolerance_s must be > 0, got {tolerance_s}")
        if flip not in FLIP_MODES:
            raise ValueError(f"flip={flip!r}; expected one of {FLIP_MODES}")
        self._flip = flip
        self._tolerance_s = float(tolerance_s)
        self._instruction_override = instruction
        self._tables: dict[Path, object] = {}
        self._row_index: dict[Path, np.ndarray] = {}
        info_path = self._root / "meta" / "info.json"
        if not info_path.is_file():
            raise FileNotFoundError(f"{info_path} not found: {self._root} is not a LeRobot dataset directory")
        try:
            info = json.loads(info_path.read_text())
        except json.JSONDecodeError as err:
            raise DatasetFormatError(f"{info_path}: not valid JSON ({err})") from err
        self._info = info
        version = str(info.get("codebase_version", ""))
        if not version.startswith("v3."):
            raise DatasetFormatError(
                f"{info_path}: codebase_version {version!r}; this reader supports LeRobot v3.x "
                "(convert v2.1 datasets with lerobot's convert_dataset_v21_to_v30)"
            )
        for key in ("fps", "features"):
            if key not in info:
                raise DatasetFormatError(f"{info_path}: missing field {key!r}")
        self._fps = float(info["fps"])
        features = info["features"]
        self._features = features
        self._data_path = info.get("data_path", DEFAULT_DATA_PATH)
        self._video_path = info.get("video_path", DEFAULT_VIDEO_PATH)

        if action_key not in features:
            raise DatasetFormatError(
                f"{info_path}: features has no {action_key!r}; features are {sorted(features)}"
            )
        self._action_key = action_key
        self._action_dim = self._vector_dim(action_key, info_path)
        if state_key == "auto":
            state_key = "observation.state" if "observation.state" in features else None
        if state_key is not None and state_key not in features:
            raise DatasetFormatError(
                f"{info_path}: features has no {state_key!r}; features are {sorted(features)}"
            )
        self._state_key = state_key
        self._state_dim = self._vector_dim(state_key, info_path) if state_key else None
        self._cameras = self._resolve_cameras(cameras, info_path)
        self._image_shapes = {}
        for cam, key in self._cameras.items():
            shape = features[key].get("shape")
            names = features[key].get("names") or []
            if not shape or len(shape) != 3:
                raise DatasetFormatError(f"{info_path}: features[{key!r}].shape {shape}, expected (h, w, 3)")
            if names and list(names)[:1] == ["channels"]:  # (3, h, w) layout
                self._image_shapes[cam] = (int(shape[1]), int(shape[2]))
            else:
                self._image_shapes[cam] = (int(shape[0]), int(shape[1]))
        if any(features[k]["dtype"] == "video" for k in self._cameras.values()) and "video_path" not in info:
            raise DatasetFormatError(f"{info_path}: video features but no 'video_path' template")

        self._episodes = self._load_episodes(episodes)
        self._tasks = self._load_tasks()
        self._subset = episodes is not None
        self._instructions = [self._episode_instruction(i) for i in range(len(self._episodes))]
        files = sorted((self._root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
        referenced = sorted({str(p) for i in range(len(self._episodes)) for p in self._episode_files(i)})
        self._fingerprint = f"{self._root.resolve()}:" + hash_json(
            {
                "info": info,
                "meta": [file_fingerprint(p) for p in files],
                "files": [file_fingerprint(p) for p in referenced if Path(p).exists()],
                "episodes": [int(r["episode_index"]) for r in self._episodes],
                "cameras": self._cameras,
                "action": action_key,
                "state": state_key,
                "instruction": instruction,
                "flip": flip,
            }
        )

    # -- metadata ---------------------------------------------------------------------------

    def _vector_dim(self, key: str, where: Path) -> int:
        ft = self._features[key]
        shape = ft.get("shape")
        if not shape or len(shape) != 1 or not str(ft.get("dtype", "")).startswith(("float", "int")):
            raise DatasetFormatError(f"{where}: features[{key!r}] must be a 1-D numeric vector, got {ft}")
        return int(shape[0])

    def _resolve_cameras(self, cameras, where: Path) -> dict[str, str]:
        visual = [k for k, ft in self._features.items() if ft.get("dtype") in VISUAL_DTYPES]
        if isinstance(cameras, str):
            raise ValueError(f"cameras must be a sequence or mapping, got the string {cameras!r}")
        if isinstance(cameras, Mapping):
            mapping = {str(k): str(v) for k, v in cameras.items()}
        elif cameras is not None:
            mapping = {}
            for cam in cameras:
                key = cam if cam in self._features else IMAGE_KEY_PREFIX + cam
                mapping[cam] = key
        else:
            mapping = {k.removeprefix(IMAGE_KEY_PREFIX): k for k in visual}
        for cam, key in mapping.items():
            if key not in visual:
                raise DatasetFormatError(
                    f"{where}: camera {cam!r} -> feature {key!r} is not a video/image feature; "
                    f"visual features are {visual}"
                )
        if not mapping:
            raise DatasetFormatError(
                f"{where}: no video or image features; features are {sorted(self._features)}"
            )
        return mapping

    def _load_episodes(self, selected: Sequence[int] | None) -> list[dict]:
        import pyarrow.parquet as pq

        files = sorted((self._root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
        if not files:
            raise DatasetFormatError(f"{self._root / 'meta/episodes'}: no chunk-XXX/file-XXX.parquet files")
        needed = list(_EPISODE_COLUMNS)
        for key in self._cameras.values():
            if self._features[key]["dtype"] == "video":
                needed += [f"videos/{key}/{c}" for c in _VIDEO_COLUMNS]
        rows: list[dict] = []
        for path in files:
            try:
                schema = pq.read_schema(path)
                cols = [c for c in needed + ["tasks"] if c in schema.names]
                missing = [c for c in needed if c not in schema.names]
                if missing:
                    raise DatasetFormatError(f"{path}: missing episode columns {missing}")
                rows += pq.read_table(path, columns=cols).to_pylist()
            except DatasetFormatError:
                raise
            except Exception as err:  # pyarrow raises ArrowInvalid / OSError on corrupt files
                raise DatasetFormatError(
                    f"{path}: cannot read episodes parquet (corrupt or truncated?): {err}"
                ) from err
        rows.sort(key=lambda r: r["episode_index"])
        by_index = {int(r["episode_index"]): r for r in rows}
        if len(by_index) != len(rows):
            raise DatasetFormatError(f"{self._root / 'meta/episodes'}: duplicate episode_index values")
        if selected is not None:
            unknown = [int(e) for e in selected if int(e) not in by_index]
            if unknown:
                raise ValueError(
                    f"episodes {unknown[:10]} not in {self._root} (episode_index 0..{max(by_index)}, "
                    f"{len(by_index)} episodes)"
                )
            rows = [by_index[int(e)] for e in selected]
        for r in rows:
            if int(r["length"]) < 1 or int(r["dataset_to_index"]) - int(r["dataset_from_index"]) != int(
                r["length"]
            ):
                raise DatasetFormatError(
                    f"{self._root / 'meta/episodes'}: episode {r['episode_index']} has length {r['length']} "
                    f"but dataset_from_index..to_index = {r['dataset_from_index']}..{r['dataset_to_index']}"
                )
        if not rows:
            raise ValueError(f"no episodes selected from {self._root}")
        return rows

    def _load_tasks(self) -> dict[int, str]:
        import pyarrow.parquet as pq

        path = self._root / "meta" / "tasks.parquet"
        if not path.is_file():
            return {}
        try:
            table = pq.read_table(path)
        except Exception as err:
            raise DatasetFormatError(f"{path}: cannot read tasks parquet: {err}") from err
        text_col = None
        if "task" in table.column_names:
            text_col = "task"
        else:
            meta = table.schema.metadata or {}
            pandas_meta = json.loads(meta.get(b"pandas", b"{}"))
            index_cols = [c for c in pandas_meta.get("index_columns", []) if isinstance(c, str)]
            for c in index_cols + ["__index_level_0__"]:
                if c in table.column_names:
                    text_col = c
                    break
        if text_col is None or "task_index" not in table.column_names:
            raise DatasetFormatError(
                f"{path}: expected columns 'task_index' and the task string ('task' or the pandas index), "
                f"got {table.column_names}"
            )
        return dict(zip(table["task_index"].to_pylist(), table[text_col].to_pylist(), strict=True))

    def _episode_instruction(self, i: int) -> str:
        """The episode's first task (episodes with several tasks are rare; DROID and LIBERO have one)."""
        if self._instruction_override is not None:
            return self._instruction_override
        row = self._episodes[i]
        tasks = row.get("tasks")
        if tasks:
            return str(tasks[0])
        # No `tasks` column: the task_index of the episode's first frame.
        table = self._data_rows(i, ["task_index"])
        task_index = int(table["task_index"][0].as_py())
        if task_index not in self._tasks:
            raise DatasetFormatError(
                f"{self._root / 'meta/tasks.parquet'}: no task with task_index {task_index} "
                f"(episode {row['episode_index']})"
            )
        return self._tasks[task_index]

    # -- data and video files ---------------------------------------------------------------

    def _episode_files(self, i: int) -> list[Path]:
        files = [self._data_file(i)]
        for key in self._cameras.values():
            if self._features[key]["dtype"] == "video":
                files.append(self._video_file(i, key))
        return files

    def _data_file(self, i: int) -> Path:
        row = self._episodes[i]
        return self._root / self._data_path.format(
            chunk_index=int(row["data/chunk_index"]), file_index=int(row["data/file_index"])
        )

    def _video_file(self, i: int, key: str) -> Path:
        row = self._episodes[i]
        return self._root / self._video_path.format(
            video_key=key,
            chunk_index=int(row[f"videos/{key}/chunk_index"]),
            file_index=int(row[f"videos/{key}/file_index"]),
        )

    def _data_rows(self, i: int, columns: list[str]):
        """The pyarrow rows of episode i (sorted by frame_index), restricted to `columns`."""
        import pyarrow.parquet as pq

        path = self._data_file(i)
        if path not in self._row_index:
            if not path.is_file():
                raise DatasetFormatError(
                    f"{path}: data file of episode {self._episodes[i]['episode_index']} missing"
                )
            try:
                ep = pq.read_table(path, columns=["episode_index"])["episode_index"]
            except Exception as err:
                raise DatasetFormatError(
                    f"{path}: cannot read data parquet (corrupt or truncated?): {err}"
                ) from err
            self._row_index[path] = ep.to_numpy()
        ep_col = self._row_index[path]
        rows = np.flatnonzero(ep_col == int(self._episodes[i]["episode_index"]))
        length = int(self._episodes[i]["length"])
        if len(rows) != length:
            raise DatasetFormatError(
                f"{path}: {len(rows)} rows for episode {self._episodes[i]['episode_index']}, expected its length {length}"
            )
        key = (path, tuple(columns))
        table = self._tables.get(key)
        if table is None:
            try:
                schema = pq.read_schema(path)
                missing = [c for c in columns if c not in schema.names]
                if missing:
                    raise DatasetFormatError(f"{path}: missing columns {missing}; columns are {schema.names}")
                table = pq.read_table(
                    path, columns=list(dict.fromkeys(columns + ["frame_index"])), memory_map=True
                )
            except DatasetFormatError:
                raise
            except Exception as err:
                raise DatasetFormatError(
                    f"{path}: cannot read data parquet (corrupt or truncated?): {err}"
                ) from err
            if len(self._tables) > 8:
                self._tables.clear()
            self._tables[key] = table
        sub = table.take(rows)
        frame_index = sub["frame_index"].to_numpy()
        if not np.array_equal(frame_index, np.arange(length)):
            order = np.argsort(frame_index, kind="stable")
            if not np.array_equal(frame_index[order], np.arange(length)):
                raise DatasetFormatError(
                    f"{path}: frame_index of episode {self._episodes[i]['episode_index']} is not 0..{length - 1}"
                )
            sub = sub.take(order)
        return sub

    def _vector(self, i: int, key: str, dim: int) -> np.ndarray:
        i = self.check_episode(i)
        sub = self._data_rows(i, [key])
        where = f"{self._data_file(i)}:{key}"
        return _list_column_to_numpy(sub[key], dim, sub.num_rows, where).astype(np.float32)

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_tables"] = {}
        return state

    # -- EpisodeReader -----------------------------------------------------------------------

    @property
    def path(self) -> Path:
        return self._root

    @property
    def info(self) -> dict:
        return self._info

    @property
    def fps(self) -> float:
        return self._fps

    @property
    def num_episodes(self) -> int:
        return len(self._episodes)

    def episode_length(self, i: int) -> int:
        return int(self._episodes[self.check_episode(i)]["length"])

    def episode_index(self, i: int) -> int:
        """The dataset's own episode_index of reader episode i."""
        return int(self._episodes[self.check_episode(i)]["episode_index"])

    @property
    def camera_keys(self) -> tuple[str, ...]:
        return tuple(self._cameras)

    @property
    def camera_features(self) -> dict[str, str]:
        return dict(self._cameras)

    @property
    def action_dim(self) -> int:
        return self._action_dim

    @property
    def state_dim(self) -> int | None:
        return self._state_dim

    def instruction(self, i: int) -> str:
        return self._instructions[self.check_episode(i)]

    def image_shape(self, camera: str) -> tuple[int, int]:
        return self._image_shapes[self.check_camera(camera)]

    @property
    def fingerprint(self) -> str:
        return self._fingerprint

    def read_actions(self, i: int) -> np.ndarray:
        return self._vector(i, self._action_key, self._action_dim)  # (T, Da)

    def read_state(self, i: int) -> np.ndarray:
        if self._state_key is None:
            raise ValueError(f"{self._root} was opened without state (state_key=None)")
        return self._vector(i, self._state_key, self._state_dim)  # (T, Ds)

    def read_images(
        self, i: int, camera: str, frame_indices: Sequence[int] | np.ndarray | None = None
    ) -> np.ndarray:
        i = self.check_episode(i)
        key = self._cameras[self.check_camera(camera)]
        length = self.episode_length(i)
        idx = as_frame_indices(frame_indices, length, f"{self._root}:{key}")
        h, w = self._image_shapes[camera]
        if self._features[key]["dtype"] == "video":
            path = self._video_file(i, key)
            if not path.is_file():
                raise DatasetFormatError(
                    f"{path}: video of camera {key!r} for episode {self.episode_index(i)} missing"
                )
            start = float(self._episodes[i][f"videos/{key}/from_timestamp"])
            frames = decode_video_frames(path, start + idx / self._fps, self._tolerance_s)  # (n, h', w', 3)
            where = str(path)
        else:
            frames = self._decode_image_column(i, key, idx)
            where = f"{self._data_file(i)}:{key}"
        if frames.shape[1:] != (h, w, 3):
            raise DatasetFormatError(f"{where}: frames are {frames.shape[1:]}, info.json says {(h, w, 3)}")
        return apply_flip(frames, self._flip)

    def _decode_image_column(self, i: int, key: str, idx: np.ndarray) -> np.ndarray:
        import io

        from PIL import Image

        sub = self._data_rows(i, [key])
        cells = sub[key].take(idx).to_pylist()
        out = []
        for cell in cells:
            data = cell.get("bytes") if isinstance(cell, dict) else cell
            if not data:
                raise DatasetFormatError(f"{self._data_file(i)}:{key}: image cell without embedded bytes")
            out.append(np.asarray(Image.open(io.BytesIO(data)).convert("RGB")))
        return np.stack(out)  # (n, h, w, 3)

    def precomputed_stats(self) -> dict[str, dict[str, np.ndarray]] | None:
        """meta/stats.json for action (and state), when the reader covers the whole dataset."""
        path = self._root / "meta" / "stats.json"
        if self._subset or not path.is_file():
            return None
        try:
            raw = json.loads(path.read_text())
        except json.JSONDecodeError as err:
            raise DatasetFormatError(f"{path}: not valid JSON ({err})") from err
        out = {}
        for name, key, dim in (
            ("action", self._action_key, self._action_dim),
            ("state", self._state_key, self._state_dim),
        ):
            if key is None:
                continue
            if key not in raw:
                return None
            entry = {}
            for stat in ("min", "max", "mean", "std"):
                if stat not in raw[key]:
                    raise DatasetFormatError(f"{path}: stats of {key!r} lack {stat!r}")
                value = np.asarray(raw[key][stat], dtype=np.float64).reshape(-1)
                if value.shape != (dim,):
                    raise DatasetFormatError(
                        f"{path}: {key}.{stat} has shape {value.shape}, expected ({dim},)"
                    )
                entry[stat] = value
            count = raw[key].get("count", [self.total_frames])
            entry["count"] = int(np.asarray(count).reshape(-1)[0])
            out[name] = entry
        return out


# ---------------------------------------------------------------------------------------------
# Writer


def _pick_codec(codec: str) -> str:
    import av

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
        import av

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
        import av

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
    import av
    import pyarrow as pa
    import pyarrow.parquet as pq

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
    tmp = root.with_name(f".{root.name}.tmp-{os.getpid()}")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)

    cameras: list[str] | None = None
    shapes: dict[str, tuple[int, int]] = {}
    action_dim = state_dim = None
    tasks: dict[str, int] = {}
    episode_rows: list[dict] = []
    all_actions, all_states = [], []
    image_sums: dict[str, np.ndarray] = {}
    image_sq: dict[str, np.ndarray] = {}
    image_min: dict[str, np.ndarray] = {}
    image_max: dict[str, np.ndarray] = {}
    file_number, file_episodes = 0, 0
    file_rows: dict[str, list] = {}
    videos: dict[str, _VideoFile] = {}
    global_index = 0

    def location(n: int) -> tuple[int, int]:
        return n // chunks_size, n % chunks_size

    def flush_file() -> None:
        nonlocal file_rows, videos
        if not file_rows.get("index"):
            return
        chunk, fidx = location(file_number)
        columns = {
            "index": pa.array(file_rows["index"], pa.int64()),
            "episode_index": pa.array(file_rows["episode_index"], pa.int64()),
            "frame_index": pa.array(file_rows["frame_index"], pa.int64()),
            "timestamp": pa.array(file_rows["timestamp"], pa.float32()),
            "task_index": pa.array(file_rows["task_index"], pa.int64()),
        }
        acts = np.concatenate(file_rows["action"]).astype(np.float32)  # (N, Da)
        columns["action"] = pa.FixedSizeListArray.from_arrays(pa.array(acts.reshape(-1)), action_dim)
        if state_dim is not None:
            st = np.concatenate(file_rows["state"]).astype(np.float32)  # (N, Ds)
            columns["observation.state"] = pa.FixedSizeListArray.from_arrays(
                pa.array(st.reshape(-1)), state_dim
            )
        path = tmp / DEFAULT_DATA_PATH.format(chunk_index=chunk, file_index=fidx)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table(columns), path)
        for video in videos.values():
            video.close()
        file_rows = {}
        videos = {}

    try:
        for ep in episodes:
            if cameras is None:
                cameras = list(ep.images)
                action_dim = ep.actions.shape[1]
                state_dim = ep.state.shape[1] if ep.state is not None else None
                for cam in cameras:
                    h, w = ep.images[cam].shape[1:3]
                    if pix_fmt == "yuv420p" and (h % 2 or w % 2):
                        raise ValueError(f"camera {cam!r}: {h}x{w} frames; yuv420p video needs even sides")
                    shapes[cam] = (h, w)
            n = len(episode_rows)
            if list(ep.images) != cameras:
                raise ValueError(f"episode {n}: cameras {list(ep.images)}, expected {cameras}")
            if ep.actions.shape[1] != action_dim:
                raise ValueError(f"episode {n}: action dim {ep.actions.shape[1]}, expected {action_dim}")
            if (ep.state is None) != (state_dim is None) or (
                ep.state is not None and ep.state.shape[1] != state_dim
            ):
                raise ValueError(
                    f"episode {n}: state {None if ep.state is None else ep.state.shape}, expected dim {state_dim}"
                )
            for cam in cameras:
                if ep.images[cam].shape[1:3] != shapes[cam]:
                    raise ValueError(
                        f"episode {n}: camera {cam!r} frames {ep.images[cam].shape[1:3]}, expected {shapes[cam]}"
                    )
            if episodes_per_file is not None and file_episodes == episodes_per_file:
                flush_file()
                file_number += 1
                file_episodes = 0
            T = ep.length
            task_index = tasks.setdefault(ep.instruction, len(tasks))
            chunk, fidx = location(file_number)
            row = {
                "episode_index": n,
                "tasks": [ep.instruction],
                "length": T,
                "data/chunk_index": chunk,
                "data/file_index": fidx,
                "dataset_from_index": global_index,
                "dataset_to_index": global_index + T,
            }
            for cam in cameras:
                key = IMAGE_KEY_PREFIX + cam
                if cam not in videos:
                    path = tmp / DEFAULT_VIDEO_PATH.format(video_key=key, chunk_index=chunk, file_index=fidx)
                    videos[cam] = _VideoFile(path, fps, *shapes[cam], codec, crf, gop, pix_fmt)
                start = videos[cam].frames / fps
                videos[cam].append(ep.images[cam])
                row[f"videos/{key}/chunk_index"] = chunk
                row[f"videos/{key}/file_index"] = fidx
                row[f"videos/{key}/from_timestamp"] = start
                row[f"videos/{key}/to_timestamp"] = start + T / fps
                px = ep.images[cam].reshape(-1, 3).astype(np.float64) / 255.0  # (T*h*w, 3)
                image_sums[cam] = image_sums.get(cam, 0) + px.sum(0)
                image_sq[cam] = image_sq.get(cam, 0) + (px**2).sum(0)
                image_min[cam] = np.minimum(image_min.get(cam, np.ones(3)), px.min(0))
                image_max[cam] = np.maximum(image_max.get(cam, np.zeros(3)), px.max(0))
            row["meta/episodes/chunk_index"] = 0
            row["meta/episodes/file_index"] = 0
            for stat, value in _feature_stats(ep.actions).items():
                row[f"stats/action/{stat}"] = value
            if ep.state is not None:
                for stat, value in _feature_stats(ep.state).items():
                    row[f"stats/observation.state/{stat}"] = value
            episode_rows.append(row)
            file_rows.setdefault("index", []).extend(range(global_index, global_index + T))
            file_rows.setdefault("episode_index", []).extend([n] * T)
            file_rows.setdefault("frame_index", []).extend(range(T))
            file_rows.setdefault("timestamp", []).extend((np.arange(T) / fps).tolist())
            file_rows.setdefault("task_index", []).extend([task_index] * T)
            file_rows.setdefault("action", []).append(ep.actions)
            if ep.state is not None:
                file_rows.setdefault("state", []).append(ep.state)
                all_states.append(ep.state)
            all_actions.append(ep.actions)
            global_index += T
            file_episodes += 1
        if not episode_rows:
            raise ValueError("write_lerobot_v3: no episodes given")
        flush_file()

        ep_path = tmp / EPISODES_PATH.format(chunk_index=0, file_index=0)
        ep_path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_pylist(episode_rows), ep_path)
        _write_tasks(tmp / "meta" / "tasks.parquet", tasks)

        total = global_index
        features: dict[str, dict] = {}
        for cam in cameras:
            h, w = shapes[cam]
            features[IMAGE_KEY_PREFIX + cam] = {
                "dtype": "video",
                "shape": [h, w, 3],
                "names": ["height", "width", "channels"],
                "info": {
                    "video.height": h,
                    "video.width": w,
                    "video.codec": av.codec.Codec(codec, "w").canonical_name,  # h264, av1, mpeg4
                    "video.pix_fmt": pix_fmt,
                    "video.is_depth_map": False,
                    "video.fps": fps,
                    "video.channels": 3,
                    "has_audio": False,
                },
            }
        features["action"] = {
            "dtype": "float32",
            "shape": [action_dim],
            "names": list(action_names) if action_names else None,
        }
        if state_dim is not None:
            features["observation.state"] = {
                "dtype": "float32",
                "shape": [state_dim],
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
        info = {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": robot_type,
            "total_episodes": len(episode_rows),
            "total_frames": total,
            "total_tasks": len(tasks),
            "chunks_size": chunks_size,
            "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 500,
            "fps": fps,
            "splits": {"train": f"0:{len(episode_rows)}"},
            "data_path": DEFAULT_DATA_PATH,
            "video_path": DEFAULT_VIDEO_PATH,
            "features": features,
        }
        stats = {"action": _feature_stats(np.concatenate(all_actions))}
        if all_states:
            stats["observation.state"] = _feature_stats(np.concatenate(all_states))
        for cam in cameras:
            n_px = total * shapes[cam][0] * shapes[cam][1]
            mean = image_sums[cam] / n_px
            std = np.sqrt(np.maximum(image_sq[cam] / n_px - mean**2, 0.0))
            stats[IMAGE_KEY_PREFIX + cam] = {
                "min": image_min[cam].reshape(3, 1, 1).tolist(),
                "max": image_max[cam].reshape(3, 1, 1).tolist(),
                "mean": mean.reshape(3, 1, 1).tolist(),
                "std": std.reshape(3, 1, 1).tolist(),
                "count": [total],
            }
        (tmp / "meta" / "info.json").write_text(json.dumps(info, indent=4))
        (tmp / "meta" / "stats.json").write_text(json.dumps(stats, indent=4))
    except BaseException:
        for video in videos.values():
            try:
                video.container.close()
            except Exception:
                pass
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if root.exists():
        trash = root.with_name(f".{root.name}.old-{os.getpid()}")
        os.replace(root, trash)
        os.replace(tmp, root)
        shutil.rmtree(trash)
    else:
        os.replace(tmp, root)
    return info


def _write_tasks(path: Path, tasks: dict[str, int]) -> None:
    """tasks.parquet as pandas writes it (index "task", column "task_index"), so LeRobot reads it."""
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
