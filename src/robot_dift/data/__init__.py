"""Demonstration datasets: readers (robomimic HDF5, LeRobot v3.0), training windows, statistics, caches.

Usage:

    reader = open_dataset("demos.hdf5")                       # or a LeRobot v3.0 directory
    windows = WindowedDataset(reader, WindowConfig(image_size=64, in_memory=True))
    loader = DataLoader(windows, batch_size=64, shuffle=True, collate_fn=collate_windows)
    action_norm = MinMaxNormalizer.from_stats(dataset_stats(reader)["action"])
"""

from robot_dift.data.base import DatasetFormatError, Episode, EpisodeReader, episodes_from_reader
from robot_dift.data.cache import FrameFeatureCache, TextEmbeddingCache, model_fingerprint
from robot_dift.data.hdf5 import RobomimicHDF5Reader, write_robomimic_hdf5
from robot_dift.data.lerobot_reader import LeRobotV3Reader
from robot_dift.data.lerobot_writer import write_lerobot_v3
from robot_dift.data.registry import (
    DatasetFormat,
    dataset_formats,
    open_dataset,
    open_dataset_with_state,
    register_format,
)
from robot_dift.data.stats import FeatureStats, MinMaxNormalizer, compute_stats, dataset_stats
from robot_dift.data.windows import WindowConfig, WindowedDataset, collate_windows, split_episodes

__all__ = [
    "DatasetFormat",
    "DatasetFormatError",
    "Episode",
    "EpisodeReader",
    "FeatureStats",
    "FrameFeatureCache",
    "LeRobotV3Reader",
    "MinMaxNormalizer",
    "RobomimicHDF5Reader",
    "TextEmbeddingCache",
    "WindowConfig",
    "WindowedDataset",
    "collate_windows",
    "compute_stats",
    "dataset_formats",
    "dataset_stats",
    "episodes_from_reader",
    "model_fingerprint",
    "open_dataset",
    "open_dataset_with_state",
    "register_format",
    "split_episodes",
    "write_lerobot_v3",
    "write_robomimic_hdf5",
]
