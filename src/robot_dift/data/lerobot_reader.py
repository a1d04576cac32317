"""Read a LeRobot dataset v3.0 directory (parquet + MP4) as episodes; layout in `lerobot_format`.

    reader = LeRobotV3Reader("droid_subset", cameras=["exterior_1_left"], episodes=[0, 5])
    actions = reader.read_actions(0)                      # (T, Da) float32
    frames = reader.read_images(0, "exterior_1_left", [0, 10])   # (2, h, w, 3) uint8, decoded MP4

pyarrow and PyAV are imported inside the functions that need them: `robot_dift.data` is imported
by the policy and the server, which never read a dataset, and the two cost ~0.25 s to import.
"""

from __future__ import annotations

import io
import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Literal

import numpy as np
from PIL import Image

from robot_dift.data.base import (
    FLIP_MODES,
    DatasetFormatError,
    EpisodeReader,
    FlipMode,
    apply_flip,
    as_frame_indices,
    file_fingerprint,
    hash_json,
)
from robot_dift.data.lerobot_format import (
    DEFAULT_VIDEO_PATH,
    EPISODE_COLUMNS,
    EPISODES_DIR,
    IMAGE_KEY_PREFIX,
    INFO_PATH,
    STATS_PATH,
    TASKS_PATH,
    VIDEO_COLUMNS,
    read_info,
)


def is_lerobot_dir(path: Path) -> bool:
    """True when `path` is a directory holding meta/info.json: the registry's probe."""
    return path.is_dir() and (path / INFO_PATH).is_file()


def why_not_lerobot(path: Path) -> str | None:
    """Why a directory is not a LeRobot dataset (for open_dataset's error); None for a file."""
    if path.is_dir():
        return f"a directory without {INFO_PATH}"
    return None


def _list_column_to_numpy(column, dim: int, n: int, where: str) -> np.ndarray:
    """A (fixed-size) list column of n rows -> (n, dim) numpy."""
    import pyarrow as pa  # lazy: heavy dependency (pyarrow)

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
            f"{where}: expected {n} rows of {dim} values (the feature's shape in {INFO_PATH}), "
            f"got {flat.size} values in total"
        )
    return flat.reshape(n, dim)


def decode_video_frames(
    path: str | os.PathLike, timestamps: Sequence[float] | np.ndarray, tolerance_s: float
) -> np.ndarray:
    """(n, h, w, 3) uint8 RGB frames at `timestamps` (seconds) of an MP4, in the order given.

    Seeks once to the keyframe before the earliest timestamp and decodes forward; each requested
    time must be matched by a decoded frame within `tolerance_s`, else DatasetFormatError.
    """
    import av  # lazy: heavy dependency (PyAV)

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
        info_path = self._root / INFO_PATH
        if not info_path.is_file():
            raise FileNotFoundError(f"{info_path} not found: {self._root} is not a LeRobot dataset directory")
        meta = read_info(info_path)  # every malformed field raises DatasetFormatError here
        self._meta = meta
        self._info = info = meta.raw
        self._fps = meta.fps
        self._features = features = meta.features
        self._data_path = meta.data_path
        self._video_path = meta.video_path or DEFAULT_VIDEO_PATH

        self._action_key = action_key
        self._action_dim = self._vector_dim(action_key, "action_key")
        if state_key == "auto":
            state_key = "observation.state" if "observation.state" in features else None
        self._state_key = state_key
        self._state_dim = self._vector_dim(state_key, "state_key") if state_key else None
        self._cameras = self._resolve_cameras(cameras)
        self._image_shapes = {}
        for cam, key in self._cameras.items():
            shape, names = features[key].shape, features[key].names
            if isinstance(names, list) and names[:1] == ["channels"]:  # (3, h, w) layout
                self._image_shapes[cam] = (shape[1], shape[2])
            else:
                self._image_shapes[cam] = (shape[0], shape[1])

        self._episodes = self._load_episodes(episodes)
        self._check_vector_columns()
        self._tasks = self._load_tasks()
        self._subset = episodes is not None
        self._instructions = [self._episode_instruction(i) for i in range(len(self._episodes))]
        files = sorted((self._root / EPISODES_DIR).glob("chunk-*/file-*.parquet"))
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

    def _vector_dim(self, key: str, option: str) -> int:
        """Da or Ds: the length of a 1-D numeric feature (`option` names the argument that chose it)."""
        where = self._meta.path
        if key not in self._features:
            raise DatasetFormatError(
                f"{where}: features has no {key!r} ({option}={key!r}); features are {sorted(self._features)}"
            )
        ft = self._features[key]
        if len(ft.shape) != 1 or not ft.is_numeric:
            raise DatasetFormatError(
                f"{where}: features[{key!r}] must be a 1-D numeric vector (dtype float*/int*, shape [d]) "
                f"to serve as {option}, got dtype {ft.dtype!r}, shape {list(ft.shape)}"
            )
        return ft.shape[0]

    def _check_vector_columns(self) -> None:
        """info.json's action / state widths against the first data file's fixed-size list columns.

        A disagreement is info.json's to answer for (the data is what it is), so it is reported
        here, at open, rather than later as a stats.json or a data file mismatch. Variable-length
        list columns carry no width in their schema and are checked when read.
        """
        # lazy: heavy dependency (pyarrow)
        import pyarrow as pa
        import pyarrow.parquet as pq

        path = self._data_file(0)
        try:
            schema = pq.read_schema(path)
        except Exception:  # missing or corrupt: reported, with the episode, when read
            return
        for key, dim in ((self._action_key, self._action_dim), (self._state_key, self._state_dim)):
            if key is None or key not in schema.names:
                continue
            col = schema.field(key).type
            if pa.types.is_fixed_size_list(col) and col.list_size != dim:
                raise DatasetFormatError(
                    f"{self._meta.path}: features[{key!r}].shape is [{dim}], but the {key!r} column of "
                    f"{path} holds {col.list_size} values per row"
                )

    def _resolve_cameras(self, cameras) -> dict[str, str]:
        where = self._meta.path
        visual = [k for k, ft in self._features.items() if ft.is_visual]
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
        import pyarrow.parquet as pq  # lazy: heavy dependency (pyarrow)

        files = sorted((self._root / EPISODES_DIR).glob("chunk-*/file-*.parquet"))
        if not files:
            raise DatasetFormatError(f"{self._root / EPISODES_DIR}: no chunk-XXX/file-XXX.parquet files")
        needed = list(EPISODE_COLUMNS)
        for key in self._cameras.values():
            if self._features[key].dtype == "video":
                needed += [f"videos/{key}/{c}" for c in VIDEO_COLUMNS]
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
            raise DatasetFormatError(f"{self._root / EPISODES_DIR}: duplicate episode_index values")
        self._check_totals(rows)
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
                    f"{self._root / EPISODES_DIR}: episode {r['episode_index']} has length {r['length']} "
                    f"but dataset_from_index..to_index = {r['dataset_from_index']}..{r['dataset_to_index']}"
                )
        if not rows:
            raise ValueError(f"no episodes selected from {self._root}")
        return rows

    def _check_totals(self, rows: list[dict]) -> None:
        """info.json's total_episodes / total_frames against the episode table (when given)."""
        counts = {
            "total_episodes": (len(rows), "episodes"),
            "total_frames": (sum(int(r["length"]) for r in rows), "frames in its episodes"),
        }
        for key, (found, what) in counts.items():
            stated = getattr(self._meta, key)
            if stated is not None and stated != found:
                raise DatasetFormatError(
                    f"{self._meta.path}: {key} is {stated}, but {self._root / EPISODES_DIR} lists {found} {what}"
                )

    def _load_tasks(self) -> dict[int, str]:
        import pyarrow.parquet as pq  # lazy: heavy dependency (pyarrow)

        path = self._root / TASKS_PATH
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
                f"{self._root / TASKS_PATH}: no task with task_index {task_index} "
                f"(episode {row['episode_index']})"
            )
        return self._tasks[task_index]

    # -- data and video files ---------------------------------------------------------------

    def _episode_files(self, i: int) -> list[Path]:
        files = [self._data_file(i)]
        for key in self._cameras.values():
            if self._features[key].dtype == "video":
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
        import pyarrow.parquet as pq  # lazy: heavy dependency (pyarrow)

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
        if self._features[key].dtype == "video":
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
        path = self._root / STATS_PATH
        if self._subset or not path.is_file():
            return None
        try:
            raw = json.loads(path.read_text())
        except json.JSONDecodeError as err:
            raise DatasetFormatError(f"{path}: not valid JSON ({err})") from err
        if not isinstance(raw, dict):
            raise DatasetFormatError(f"{path}: the top level must be a JSON object (feature -> stats)")
        out = {}
        for name, key, dim in (
            ("action", self._action_key, self._action_dim),
            ("state", self._state_key, self._state_dim),
        ):
            if key is None:
                continue
            if key not in raw:
                return None
            if not isinstance(raw[key], dict):
                raise DatasetFormatError(f"{path}: stats of {key!r} must be a JSON object (min, max, ...)")
            entry = {}
            for stat in ("min", "max", "mean", "std"):
                if stat not in raw[key]:
                    raise DatasetFormatError(f"{path}: stats of {key!r} lack {stat!r}")
                try:
                    value = np.asarray(raw[key][stat], dtype=np.float64).reshape(-1)
                except (TypeError, ValueError) as err:
                    raise DatasetFormatError(
                        f"{path}: {key}.{stat} is not a list of numbers ({err})"
                    ) from err
                if value.shape != (dim,):
                    raise DatasetFormatError(
                        f"{path}: {key}.{stat} has shape {value.shape}, expected ({dim},) as "
                        f"features[{key!r}].shape in {INFO_PATH}"
                    )
                entry[stat] = value
            count = raw[key].get("count", [self.total_frames])
            entry["count"] = int(np.asarray(count).reshape(-1)[0])
            out[name] = entry
        return out
