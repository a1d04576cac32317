"""Training windows over any `EpisodeReader`, with Diffusion Policy's sequence padding and masks.

Paper symbol -> code name: To -> n_obs_steps, H -> horizon, Ta -> n_action_steps.

A window starts at frame `s` of an episode of length L and covers frames s .. s+H-1: the first
To of them are observed, all H are the action targets. As in Diffusion Policy's SequenceSampler,
s runs from -pad_before to L - H + pad_after with pad_before = To - 1 and pad_after = Ta - 1, so
every frame is the current frame (index To-1 of the window) of some window and the last window
still has Ta real actions to execute. Out-of-episode frames repeat the edge frame (Diffusion
Policy's padding) and are flagged: OBS_IS_PAD (To,) where the observed frame lies before the
episode, ACTION_IS_PAD (H,) where an action lies outside it (either end, as LeRobot flags them).
Episodes shorter than H - pad_after - pad_before yield no windows (as in Diffusion Policy).

Item (keys from `robot_dift.constants`):
    OBS_IMAGES    (To, V, 3, h, w) uint8       views in `cameras` order (absent with a feature cache)
    OBS_LATENTS   (To, V, c, h', w') float     only with `feature_cache`: cached per-frame latents
    OBS_STATE     (To, Ds) float32             only with `use_state`
    ACTION        (H, Da) float32              raw actions (normalise in the policy)
    ACTION_IS_PAD (H,) bool;  OBS_IS_PAD (To,) bool
    TASK          str                           the episode's instruction
    EPISODE_INDEX ()  int64;  FRAME_INDEX (To,) int64   edge-clamped observed frames (cache lookup)
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import Dataset
from tqdm.auto import tqdm

from robot_dift.constants import (
    ACTION,
    ACTION_IS_PAD,
    EPISODE_INDEX,
    FRAME_INDEX,
    OBS_IMAGES,
    OBS_IS_PAD,
    OBS_LATENTS,
    OBS_STATE,
    TASK,
)
from robot_dift.data.base import EpisodeReader


@dataclass(frozen=True)
class WindowConfig:
    """Window geometry and preprocessing. Defaults are the paper's (To=2, H=16, Ta=8)."""

    n_obs_steps: int = 2  # To
    horizon: int = 16  # H
    n_action_steps: int = 8  # Ta
    cameras: tuple[str, ...] | None = None  # None: all of the reader's cameras, in its order
    image_size: int | tuple[int, int] | None = None  # resize frames to this (h, w); None: native
    use_state: bool = False  # the paper's preset uses no proprioception
    in_memory: bool = False  # decode and resize every frame once, up front

    def __post_init__(self) -> None:
        if self.n_obs_steps < 1:
            raise ValueError(f"n_obs_steps must be >= 1, got {self.n_obs_steps=}")
        if self.horizon < self.n_obs_steps:
            raise ValueError(f"horizon must be >= n_obs_steps, got {self.horizon=} {self.n_obs_steps=}")
        if not 1 <= self.n_action_steps <= self.horizon - self.n_obs_steps + 1:
            raise ValueError(
                "n_action_steps must be in [1, horizon - n_obs_steps + 1] (executed actions are window "
                f"indices To-1 .. To-1+Ta-1), got {self.n_action_steps=} {self.horizon=} {self.n_obs_steps=}"
            )
        if self.cameras is not None:
            if isinstance(self.cameras, str) or not self.cameras:
                raise ValueError(f"cameras must be a non-empty tuple of names or None, got {self.cameras=}")
            object.__setattr__(self, "cameras", tuple(self.cameras))
        if self.image_size is not None:
            size = (
                (self.image_size, self.image_size)
                if isinstance(self.image_size, int)
                else tuple(self.image_size)
            )
            if len(size) != 2 or any(not isinstance(s, int) or s < 1 for s in size):
                raise ValueError(f"image_size must be a positive int or (h, w), got {self.image_size=}")
            object.__setattr__(self, "image_size", size)

    @property
    def pad_before(self) -> int:
        return self.n_obs_steps - 1

    @property
    def pad_after(self) -> int:
        return self.n_action_steps - 1


def window_starts(length: int, config: WindowConfig) -> np.ndarray:
    """Start frames of all windows of an episode (Diffusion Policy's SequenceSampler)."""
    return np.arange(-config.pad_before, length - config.horizon + config.pad_after + 1, dtype=np.int64)


def resize_frames(frames: np.ndarray, size: tuple[int, int] | None) -> torch.Tensor:
    """(n, h, w, 3) uint8 numpy -> (n, 3, H, W) uint8 torch; bilinear with antialiasing."""
    x = torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 3, 1, 2)  # (n, 3, h, w)
    if size is None or tuple(x.shape[-2:]) == tuple(size):
        return x.contiguous()
    y = F.interpolate(
        x.float(), size=size, mode="bilinear", antialias=True, align_corners=False
    )  # (n, 3, H, W)
    # +0.5 then truncate = round half up (values are >= 0). Not torch.round: on this CPU with busy
    # cores its multi-threaded kernel took ~10-20 ms for a (2, 3, 32, 32) tensor (0.2 ms single-threaded).
    return y.add_(0.5).clamp_(0, 255).to(torch.uint8).contiguous()


class WindowedDataset(Dataset):
    """torch Dataset of (To obs, H actions) windows over a reader's episodes.

    Args:
        reader: any EpisodeReader.
        config: window geometry, cameras, resize, state, in-memory preloading.
        episodes: reader episode indices to use (e.g. a train split); None = all.
        feature_cache: a built `FrameFeatureCache` (e.g. VAE latents per frame) for this reader;
            items then carry its entries under `feature_key` (default OBS_LATENTS) instead of
            OBS_IMAGES; dict-valued entries (several maps per frame) give {name: (To, V, ...)}.
        progress: show a progress bar while preloading.

    Actions (and state) of all episodes are loaded at construction (they are small); frames are
    read per item, or all up front with `config.in_memory` (our CPU datasets fit in memory, and
    per-item MP4 decoding would make training I/O bound).
    """

    def __init__(
        self,
        reader: EpisodeReader,
        config: WindowConfig | None = None,
        episodes: Sequence[int] | None = None,
        feature_cache=None,
        progress: bool = False,
        feature_key: str = OBS_LATENTS,
    ) -> None:
        self.reader = reader
        self.config = config = config or WindowConfig()
        self.cameras = config.cameras or reader.camera_keys
        for cam in self.cameras:
            reader.check_camera(cam)
        if config.use_state and reader.state_dim is None:
            raise ValueError(f"use_state=True but {reader.path} was opened without state (state_dim is None)")
        self.episodes = (
            list(range(reader.num_episodes))
            if episodes is None
            else [reader.check_episode(e) for e in episodes]
        )
        if not self.episodes:
            raise ValueError("episodes is empty")
        self.feature_cache = feature_cache
        self.feature_key = feature_key
        if feature_cache is not None:
            if feature_cache.dataset_fingerprint != reader.fingerprint:
                raise ValueError(
                    f"feature cache {feature_cache.directory} was built for dataset {feature_cache.dataset_fingerprint!r}, "
                    f"not {reader.fingerprint!r}"
                )
            missing = feature_cache.missing(reader, self.cameras, self.episodes)
            if missing:
                raise ValueError(
                    f"feature cache {feature_cache.directory} lacks {len(missing)} (camera, episode) entries, e.g. "
                    f"{missing[:3]}; run FrameFeatureCache.build first"
                )
        if config.image_size is None:
            shapes = {cam: reader.image_shape(cam) for cam in self.cameras}
            if feature_cache is None and len(set(shapes.values())) > 1:
                raise ValueError(f"cameras have different image sizes {shapes}; set WindowConfig.image_size")

        self._actions = {e: torch.from_numpy(reader.read_actions(e)) for e in self.episodes}  # (T, Da)
        self._state = (
            {e: torch.from_numpy(reader.read_state(e)) for e in self.episodes} if config.use_state else None
        )
        self._lengths = {e: len(self._actions[e]) for e in self.episodes}
        index = [(e, s) for e in self.episodes for s in window_starts(self._lengths[e], config)]
        self.skipped_episodes = [
            e for e in self.episodes if len(window_starts(self._lengths[e], config)) == 0
        ]
        if not index:
            raise ValueError(
                f"no windows: all {len(self.episodes)} episodes are shorter than "
                f"H - pad_before - pad_after = {config.horizon - config.pad_before - config.pad_after} frames"
            )
        self._index = np.asarray(index, dtype=np.int64)  # (N, 2) episode, start
        self._frames: dict[int, torch.Tensor] | None = None
        if config.in_memory:
            self.preload(progress)

    def preload(self, progress: bool = False) -> None:
        """Decode (and resize) every frame of the used episodes once; (T, V, 3, h, w) per episode."""
        if self.feature_cache is not None:
            self.feature_cache.preload(self.cameras, self.episodes)
            return
        frames = {}
        for e in tqdm(self.episodes, desc="preloading frames", disable=not progress, unit="episode"):
            views = [
                resize_frames(self.reader.read_images(e, cam), self.config.image_size) for cam in self.cameras
            ]
            frames[e] = torch.stack(views, dim=1)  # (T, V, 3, h, w)
        self._frames = frames

    def __len__(self) -> int:
        return len(self._index)

    def window(self, k: int) -> tuple[int, int]:
        """(episode, start frame) of window k."""
        e, s = self._index[k]
        return int(e), int(s)

    def __getitem__(self, k: int) -> dict:
        if not -len(self) <= k < len(self):
            raise IndexError(f"window {k} out of range ({len(self)} windows)")
        e, s = self.window(int(k) % len(self))
        cfg = self.config
        L = self._lengths[e]
        obs_raw = s + np.arange(cfg.n_obs_steps)  # (To,)
        act_raw = s + np.arange(cfg.horizon)  # (H,)
        obs_idx = np.clip(obs_raw, 0, L - 1)
        act_idx = np.clip(act_raw, 0, L - 1)
        item = {
            ACTION: self._actions[e][torch.from_numpy(act_idx)],  # (H, Da)
            ACTION_IS_PAD: torch.from_numpy((act_raw < 0) | (act_raw >= L)),  # (H,)
            OBS_IS_PAD: torch.from_numpy((obs_raw < 0) | (obs_raw >= L)),  # (To,)
            TASK: self.reader.instruction(e),
            EPISODE_INDEX: torch.tensor(e, dtype=torch.int64),
            FRAME_INDEX: torch.from_numpy(obs_idx),  # (To,)
        }
        if self._state is not None:
            item[OBS_STATE] = self._state[e][torch.from_numpy(obs_idx)]  # (To, Ds)
        if self.feature_cache is not None:
            views = [self.feature_cache.get(cam, e, obs_idx) for cam in self.cameras]
            if isinstance(views[0], dict):  # several maps per frame (e.g. frozen Student maps)
                item[self.feature_key] = {k: torch.stack([v[k] for v in views], dim=1) for k in views[0]}
            else:
                item[self.feature_key] = torch.stack(views, dim=1)  # (To, V, c, h', w')
        elif self._frames is not None:
            item[OBS_IMAGES] = self._frames[e][torch.from_numpy(obs_idx)]  # (To, V, 3, h, w)
        else:
            views = [
                resize_frames(self.reader.read_images(e, cam, obs_idx), cfg.image_size)
                for cam in self.cameras
            ]
            item[OBS_IMAGES] = torch.stack(views, dim=1)  # (To, V, 3, h, w)
        return item


def collate_windows(items: Sequence[dict]) -> dict:
    """Stack window items into a batch; TASK stays a list[str] of length B."""
    if not items:
        raise ValueError("collate_windows: empty batch")
    keys = items[0].keys()
    batch = {}
    for key in keys:
        values = [it[key] for it in items]
        if key == TASK:
            batch[key] = list(values)
        elif isinstance(values[0], torch.Tensor):
            batch[key] = torch.stack(values)  # (B, ...)
        elif isinstance(values[0], dict):
            batch[key] = {k: torch.stack([v[k] for v in values]) for k in values[0]}  # {name: (B, ...)}
        else:
            raise TypeError(f"collate_windows: cannot batch key {key!r} of type {type(values[0]).__name__}")
    return batch


def split_episodes(num_episodes: int, val_fraction: float, seed: int = 0) -> tuple[list[int], list[int]]:
    """A seeded (train, val) split of episode indices; val gets round(val_fraction * N) episodes."""
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
    order = np.random.default_rng(seed).permutation(num_episodes)
    n_val = int(round(val_fraction * num_episodes))
    return sorted(order[n_val:].tolist()), sorted(order[:n_val].tolist())
