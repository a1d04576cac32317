"""Action / state statistics and the min-max normaliser the policy stores in its checkpoint.

Diffusion Policy normalises actions to [-1, 1] by their per-dimension min and max (docs/facts.md
section 3): y = 2 (x - min) / (max - min) - 1. A dimension that never changes in the data
(max - min <= eps, e.g. an unused gripper channel) has no scale; it is mapped to y = 0 and
back to its constant value (min + max) / 2 - an explicit rule rather than a division by ~0.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from robot_dift.data.base import EpisodeReader


@dataclass
class FeatureStats:
    """Per-dimension statistics of one feature over `count` frames (float64 arrays of shape (D,))."""

    min: np.ndarray
    max: np.ndarray
    mean: np.ndarray
    std: np.ndarray
    count: int

    def __post_init__(self) -> None:
        for name in ("min", "max", "mean", "std"):
            value = np.asarray(getattr(self, name), dtype=np.float64).reshape(-1)
            setattr(self, name, value)
        shapes = {name: getattr(self, name).shape for name in ("min", "max", "mean", "std")}
        if len(set(shapes.values())) != 1:
            raise ValueError(f"FeatureStats arrays differ in shape: {shapes}")
        if np.any(self.max < self.min):
            raise ValueError(
                f"FeatureStats: max < min in dims {np.flatnonzero(self.max < self.min).tolist()}"
            )
        self.count = int(self.count)

    @property
    def dim(self) -> int:
        return len(self.min)

    def to_dict(self) -> dict:
        return {k: getattr(self, k).tolist() for k in ("min", "max", "mean", "std")} | {"count": self.count}

    @classmethod
    def from_dict(cls, d: Mapping) -> FeatureStats:
        return cls(**{k: d[k] for k in ("min", "max", "mean", "std", "count")})


class _Accumulator:
    """Streaming min / max / mean / std in float64 (sums of x and x^2 over frames)."""

    def __init__(self) -> None:
        self.n = 0
        self.sum = self.sq = self.min = self.max = None

    def add(self, x: np.ndarray) -> None:  # (T, D)
        x = x.astype(np.float64)
        if self.n == 0:
            self.sum, self.sq = x.sum(0), (x**2).sum(0)
            self.min, self.max = x.min(0), x.max(0)
        else:
            if x.shape[1] != len(self.sum):
                raise ValueError(f"feature dim changed from {len(self.sum)} to {x.shape[1]}")
            self.sum += x.sum(0)
            self.sq += (x**2).sum(0)
            self.min = np.minimum(self.min, x.min(0))
            self.max = np.maximum(self.max, x.max(0))
        self.n += len(x)

    def result(self) -> FeatureStats:
        mean = self.sum / self.n
        std = np.sqrt(np.maximum(self.sq / self.n - mean**2, 0.0))
        return FeatureStats(min=self.min, max=self.max, mean=mean, std=std, count=self.n)


def compute_stats(
    reader: EpisodeReader, episodes: Sequence[int] | None = None, include_state: bool = True
) -> dict[str, FeatureStats]:
    """{"action": ..., "state": ...} over the given episodes (all by default), read from the files."""
    episodes = range(reader.num_episodes) if episodes is None else episodes
    acc = {"action": _Accumulator()}
    if include_state and reader.state_dim is not None:
        acc["state"] = _Accumulator()
    for e in episodes:
        acc["action"].add(reader.read_actions(e))
        if "state" in acc:
            acc["state"].add(reader.read_state(e))
    if acc["action"].n == 0:
        raise ValueError("compute_stats: no frames (empty episode list)")
    return {k: a.result() for k, a in acc.items()}


def dataset_stats(
    reader: EpisodeReader, episodes: Sequence[int] | None = None, use_precomputed: bool = True
) -> dict[str, FeatureStats]:
    """Statistics for normalisation: the dataset's own (LeRobot meta/stats.json) when they cover
    exactly the episodes used, else computed from the data."""
    if use_precomputed and (episodes is None or list(episodes) == list(range(reader.num_episodes))):
        pre = reader.precomputed_stats()
        if pre is not None and "action" in pre:
            return {k: FeatureStats.from_dict(v) for k, v in pre.items()}
    return compute_stats(reader, episodes)


class MinMaxNormalizer(nn.Module):
    """Per-dimension affine map of [min, max] onto [-1, 1] (Diffusion Policy's action normaliser).

    Buffers `min`, `max` (D,) and `eps` () live in the state_dict, so the policy checkpoint
    carries them; `MinMaxNormalizer.from_state_dict(sd)` rebuilds one without knowing D.
    Dimensions with max - min <= eps normalise to 0 and unnormalise to (min + max) / 2.
    """

    def __init__(self, min: torch.Tensor | np.ndarray | Sequence[float], max, eps: float = 1e-6) -> None:
        super().__init__()
        lo = torch.as_tensor(np.asarray(min, dtype=np.float32)).reshape(-1)
        hi = torch.as_tensor(np.asarray(max, dtype=np.float32)).reshape(-1)
        if lo.shape != hi.shape:
            raise ValueError(f"min and max differ in shape: {tuple(lo.shape)} vs {tuple(hi.shape)}")
        if not torch.isfinite(lo).all() or not torch.isfinite(hi).all():
            raise ValueError(f"min/max must be finite, got min={lo.tolist()} max={hi.tolist()}")
        if (hi < lo).any():
            raise ValueError(f"max < min in dims {torch.nonzero(hi < lo).flatten().tolist()}")
        if eps < 0:
            raise ValueError(f"eps must be >= 0, got {eps}")
        self.register_buffer("min", lo)
        self.register_buffer("max", hi)
        self.register_buffer("eps", torch.tensor(float(eps)))

    @classmethod
    def from_stats(cls, stats: FeatureStats, eps: float = 1e-6) -> MinMaxNormalizer:
        return cls(stats.min, stats.max, eps)

    @classmethod
    def from_state_dict(cls, state_dict: Mapping[str, torch.Tensor], prefix: str = "") -> MinMaxNormalizer:
        try:
            lo, hi, eps = (state_dict[prefix + k] for k in ("min", "max", "eps"))
        except KeyError as err:
            raise KeyError(
                f"normaliser state_dict lacks {err.args[0]!r}; keys: {sorted(state_dict)}"
            ) from None
        return cls(lo, hi, float(eps))

    @property
    def dim(self) -> int:
        return self.min.numel()

    def _scale(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        span = self.max - self.min  # (D,)
        degenerate = span <= self.eps  # (D,)
        centre = (self.max + self.min) / 2  # (D,)
        half = torch.where(degenerate, torch.ones_like(span), span / 2)  # (D,)
        return centre, half, degenerate

    def _check(self, x: torch.Tensor) -> None:
        if x.shape[-1] != self.dim:
            raise ValueError(f"expected last dim {self.dim}, got shape {tuple(x.shape)}")

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        """(..., D) raw -> (..., D) in [-1, 1] over the data's range."""
        self._check(x)
        centre, half, degenerate = self._scale()
        y = (x - centre) / half  # == 2 (x - min) / (max - min) - 1
        return torch.where(degenerate, torch.zeros_like(y), y)

    def unnormalize(self, y: torch.Tensor) -> torch.Tensor:
        """(..., D) normalised -> (..., D) raw units."""
        self._check(y)
        centre, half, degenerate = self._scale()
        x = y * half + centre
        return torch.where(degenerate, centre.expand_as(x), x)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.normalize(x)

    def extra_repr(self) -> str:
        return f"dim={self.dim}"
