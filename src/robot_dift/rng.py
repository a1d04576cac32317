"""Keyed randomness: every random draw of a training step is a pure function of (seed, step, sample, stream).

A global batch split over processes and accumulation steps then gives the same update as one
process running it whole, and a resumed run draws what the uninterrupted run drew:

    rng = KeyedRandom(seed=0, step=t, ids=[4, 5, 6, 7], device=cuda)   # this micro-batch's samples
    eps = rng.randn((16, 4), stream=0)            # (4, 16, 4): row i depends on (0, t, ids[i], 0) only
    tau = rng.randint(1, 1000, stream=2)          # (4,) int64, on `device`
    per_image = rng.expand(6)                     # ids i*6 .. i*6+5: one key per image of a sample

Draws are made on the CPU from a per-row generator and moved to `device`, so the values do not
depend on the device either.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

# stream numbers in use (one per kind of draw, so no two draws of a step share a key)
STREAM_ACTION_NOISE = 0
STREAM_ACTION_TIMESTEP = 1
STREAM_TAU = 2
STREAM_TAU_NOISE = 3
STREAM_ENCODER_NOISE = 4
STREAM_FEATURE_DRAW = 5  # which cached noise draw of a stochastic frozen encoder a step reads


def key(seed: int, step: int, index: int, stream: int) -> int:
    return (((seed * 1_000_003 + step) * 1_000_033 + index) * 7919 + stream) % (2**63 - 1)


class KeyedRandom:
    def __init__(
        self,
        seed: int,
        step: int,
        ids: Sequence[int],
        device: torch.device | str = "cpu",
    ):
        self.seed, self.step = int(seed), int(step)
        self.ids = [int(i) for i in ids]
        self.device = torch.device(device)

    def __len__(self) -> int:
        return len(self.ids)

    def expand(self, k: int) -> KeyedRandom:
        """k keys per sample (ids i*k + j), e.g. one per image of a sample or per noise draw."""
        return KeyedRandom(self.seed, self.step, [i * k + j for i in self.ids for j in range(k)], self.device)

    def _generator(self, index: int, stream: int) -> torch.Generator:
        return torch.Generator().manual_seed(key(self.seed, self.step, index, stream))

    def randn(self, shape: Sequence[int], stream: int) -> torch.Tensor:
        """(len(ids), *shape) standard normal float32 on `device`."""
        rows = [torch.randn(tuple(shape), generator=self._generator(i, stream)) for i in self.ids]
        return torch.stack(rows).to(self.device)

    def randint(self, low: int, high: int, stream: int) -> torch.Tensor:
        """(len(ids),) int64 uniform in [low, high) on `device`."""
        rows = [torch.randint(low, high, (1,), generator=self._generator(i, stream)) for i in self.ids]
        return torch.cat(rows).to(self.device)
