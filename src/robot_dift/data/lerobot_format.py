"""LeRobot dataset v3.0: the on-disk layout shared by the reader and the writer.

The `lerobot` package needs Python >= 3.12 and pins an old torch (FACTS.md section 4), so the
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
`robot_dift.data.lerobot_writer` writes it.
"""

from __future__ import annotations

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
