"""LeRobot dataset v3.0: the on-disk layout shared by the reader and the writer.

The `lerobot` package needs Python >= 3.12 and pins an old torch (docs/facts.md section 4), so the
format is read and written here without it (pyarrow for parquet, PyAV for MP4). Layout of a v3.0
dataset root:

    meta/info.json                      codebase_version "v3.0", fps, features, chunks_size,
                                        data_path / video_path templates, total_episodes, ...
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

DROID 1.0.1 and LIBERO are published in this format. `robot_dift.data.lerobot_reader` reads it,
`robot_dift.data.lerobot_writer` writes it. `read_info` validates meta/info.json: every field the
reader relies on is checked once, when the dataset is opened, and a malformed one raises
DatasetFormatError naming the file, the key, what was expected and the bad value.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

from robot_dift.data.base import DatasetFormatError

CODEBASE_VERSION = "v3.0"
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
EPISODES_DIR = "meta/episodes"
DEFAULT_DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
DEFAULT_VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = EPISODES_DIR + "/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
IMAGE_KEY_PREFIX = "observation.images."
VISUAL_DTYPES = ("video", "image")
NUMERIC_DTYPE_PREFIXES = ("float", "int", "uint")
EPISODE_COLUMNS = (
    "episode_index",
    "length",
    "dataset_from_index",
    "dataset_to_index",
    "data/chunk_index",
    "data/file_index",
)
VIDEO_COLUMNS = ("chunk_index", "file_index", "from_timestamp", "to_timestamp")
# Fields of each path template: what the reader passes to str.format.
_TEMPLATE_FIELDS = {
    "data_path": {"chunk_index": 0, "file_index": 0},
    "video_path": {"video_key": IMAGE_KEY_PREFIX + "cam", "chunk_index": 0, "file_index": 0},
}


def show(value: object, limit: int = 80) -> str:
    """repr of a bad value for an error message, cut to `limit` characters."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


@dataclass(frozen=True)
class Feature:
    """One entry of info.json's `features`: dtype ("float32", "video", ...), shape, names.

    names is None, a list of strings, or a mapping (e.g. {"motors": [...]}) as LeRobot allows.
    """

    key: str
    dtype: str
    shape: tuple[int, ...]
    names: list | dict | None

    @property
    def is_visual(self) -> bool:
        return self.dtype in VISUAL_DTYPES

    @property
    def is_numeric(self) -> bool:
        return self.dtype.startswith(NUMERIC_DTYPE_PREFIXES)


@dataclass(frozen=True)
class LeRobotInfo:
    """meta/info.json, validated. `raw` is the file's JSON object as read.

    total_episodes / total_frames / chunks_size are None when the file does not give them.
    """

    path: Path
    raw: dict
    codebase_version: str
    fps: float
    features: dict[str, Feature]
    data_path: str
    video_path: str | None
    chunks_size: int | None
    total_episodes: int | None
    total_frames: int | None


def read_info(path: str | Path) -> LeRobotInfo:
    """Read and validate meta/info.json; raises DatasetFormatError on any malformed field."""
    path = Path(path)
    try:
        raw = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise DatasetFormatError(f"{path}: not valid JSON ({err})") from err
    except UnicodeDecodeError as err:
        raise DatasetFormatError(f"{path}: not UTF-8 text ({err})") from err
    if not isinstance(raw, dict):
        raise DatasetFormatError(
            f"{path}: the top level must be a JSON object (codebase_version, fps, features, ...), "
            f"got a JSON {_json_type(raw)}: {show(raw)}"
        )

    for key in ("codebase_version", "fps", "features"):
        if key not in raw:
            raise DatasetFormatError(f"{path}: missing field {key!r}; fields are {sorted(raw)}")

    version = raw["codebase_version"]
    if not isinstance(version, str) or not version.startswith("v3."):
        raise DatasetFormatError(
            f"{path}: codebase_version {show(version)}; this reader supports LeRobot v3.x "
            "(convert v2.1 datasets with lerobot's convert_dataset_v21_to_v30)"
        )

    fps = raw["fps"]
    if not _is_number(fps) or not math.isfinite(fps) or fps <= 0:
        raise DatasetFormatError(
            f"{path}: fps must be a positive number (frames per second, e.g. 20), got {show(fps)}"
        )

    features = raw["features"]
    if not isinstance(features, dict):
        raise DatasetFormatError(
            f"{path}: features must be a JSON object mapping feature keys to "
            f'{{"dtype", "shape", "names"}}, got a JSON {_json_type(features)}: {show(features)}'
        )
    if not features:
        raise DatasetFormatError(f"{path}: features is empty")
    parsed = {key: _parse_feature(path, key, ft) for key, ft in features.items()}

    data_path = _template(path, raw, "data_path", DEFAULT_DATA_PATH)
    video_path = _template(path, raw, "video_path", None)
    if video_path is None and any(ft.dtype == "video" for ft in parsed.values()):
        videos = [k for k, ft in parsed.items() if ft.dtype == "video"]
        raise DatasetFormatError(f"{path}: missing field 'video_path' (the template of video files {videos})")

    return LeRobotInfo(
        path=path,
        raw=raw,
        codebase_version=version,
        fps=float(fps),
        features=parsed,
        data_path=data_path,
        video_path=video_path,
        chunks_size=_count(path, raw, "chunks_size", minimum=1),
        total_episodes=_count(path, raw, "total_episodes", minimum=0),
        total_frames=_count(path, raw, "total_frames", minimum=0),
    )


def _json_type(value: object) -> str:
    if isinstance(value, list):
        return "array"
    if isinstance(value, dict):
        return "object"
    if isinstance(value, str):
        return "string"
    if isinstance(value, bool):
        return "boolean"
    if value is None:
        return "null"
    return "number"


def _is_number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _is_count(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _parse_feature(path: Path, key: str, ft: object) -> Feature:
    where = f"{path}: features[{key!r}]"
    if not isinstance(ft, dict):
        raise DatasetFormatError(
            f'{where} must be a JSON object {{"dtype", "shape", "names"}}, got a JSON {_json_type(ft)}: {show(ft)}'
        )
    for field in ("dtype", "shape"):
        if field not in ft:
            raise DatasetFormatError(f"{where}: missing field {field!r}; fields are {sorted(ft)}")
    dtype = ft["dtype"]
    if not isinstance(dtype, str) or not dtype:
        raise DatasetFormatError(
            f"{where}.dtype must be a string such as 'float32', 'int64', 'video' or 'image', got {show(dtype)}"
        )
    shape = ft["shape"]
    if not isinstance(shape, list) or not shape or not all(_is_count(s) and s >= 1 for s in shape):
        raise DatasetFormatError(
            f"{where}.shape must be a non-empty list of positive integers (e.g. [7], or [h, w, 3] for "
            f"video), got {show(shape)}"
        )
    if dtype in VISUAL_DTYPES and len(shape) != 3:
        raise DatasetFormatError(
            f"{where}.shape must be [h, w, c] (or [c, h, w] with names ['channels', ...]) for a {dtype} "
            f"feature, got {show(shape)}"
        )
    names = ft.get("names")
    if not (
        names is None
        or isinstance(names, dict)
        or (isinstance(names, list) and all(isinstance(n, str | list) for n in names))
    ):
        raise DatasetFormatError(
            f"{where}.names must be null, a list of strings or an object, got {show(names)}"
        )
    return Feature(key=key, dtype=dtype, shape=tuple(shape), names=names)


def _template(path: Path, raw: dict, key: str, default: str | None) -> str | None:
    if key not in raw or raw[key] is None:
        return default
    template = raw[key]
    where = f"{path}: {key}"
    fields = ", ".join("{" + f + "}" for f in _TEMPLATE_FIELDS[key])
    if not isinstance(template, str) or not template:
        raise DatasetFormatError(
            f"{where} must be a path template string using {fields}, got {show(template)}"
        )
    try:
        filled = template.format(**_TEMPLATE_FIELDS[key])
    except (KeyError, IndexError, ValueError, AttributeError) as err:
        raise DatasetFormatError(
            f"{where} {show(template)} is not a template of {fields} ({type(err).__name__}: {err})"
        ) from err
    if Path(filled).is_absolute() or ".." in Path(filled).parts:
        raise DatasetFormatError(
            f"{where} {show(template)} must be relative to the dataset root, without '..'"
        )
    return template


def _count(path: Path, raw: dict, key: str, minimum: int) -> int | None:
    if key not in raw or raw[key] is None:
        return None
    value = raw[key]
    if not _is_count(value) or value < minimum:
        raise DatasetFormatError(f"{path}: {key} must be an integer >= {minimum}, got {show(value)}")
    return value
