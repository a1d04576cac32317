"""Statistics that can tell arms apart: Wilson intervals and a paired bootstrap over seeds and layouts.

    wilson(12, 20)                       # (0.387, 0.781): the 95% score interval of 12/20
    paired_bootstrap(a, b, seed=0)       # difference of means of a and b, with a 95% interval

`a`, `b` are success arrays of shape (S, L): S training seeds x L evaluation layouts (episodes
over every task, in the same order for both arms: the same held-out layouts, paired). The
bootstrap resamples seed indices and layout indices with replacement - the same indices for both
arms, which is what pairs them (seed k fixes data order and initialisation in every arm; layout l
is the same scene) - and reads the 2.5 / 97.5 percentiles of the resampled differences. A
difference is only read as one when its interval excludes 0.
"""

from __future__ import annotations

import math

import numpy as np

Z95 = 1.959963984540054  # the 97.5% standard normal quantile


def wilson(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion (Wilson 1927); (0, 1) when n = 0."""
    if n < 0 or not 0 <= successes <= max(n, 0):
        raise ValueError(f"need 0 <= successes <= n; got successes={successes}, n={n}")
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    lo = 0.0 if successes == 0 else max(0.0, centre - half)  # exact at the ends (no rounding residue)
    hi = 1.0 if successes == n else min(1.0, centre + half)
    return lo, hi


def paired_bootstrap(
    a: np.ndarray,
    b: np.ndarray,
    resamples: int = 10_000,
    seed: int = 0,
    level: float = 0.95,
    strata: np.ndarray | None = None,
) -> dict[str, float]:
    """mean(a) - mean(b) with a paired percentile-bootstrap interval over seeds and layouts.

    a, b: (S, L) arrays (1 = success). `strata` (L,) labels (e.g. the task of each layout): layouts
    are resampled within each stratum, so every resample keeps each task's share of episodes.
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 2 or 0 in a.shape:
        raise ValueError(f"a and b must be (seeds, layouts) arrays of one shape; got {a.shape} and {b.shape}")
    s, n = a.shape
    rng = np.random.default_rng(seed)
    seeds = rng.integers(0, s, size=(resamples, s))  # (R, S)
    if strata is None:
        layouts = rng.integers(0, n, size=(resamples, n))  # (R, L)
    else:
        strata = np.asarray(strata)
        if strata.shape != (n,):
            raise ValueError(f"strata must have one label per layout ({n}); got shape {strata.shape}")
        layouts = np.empty((resamples, n), dtype=np.int64)
        for label in np.unique(strata):
            idx = np.flatnonzero(strata == label)
            layouts[:, idx] = idx[rng.integers(0, len(idx), size=(resamples, len(idx)))]
    d = a - b  # (S, L) paired differences
    # mean over the resampled seeds and layouts: d[seeds][:, :, layouts] without the (R, S, L) copy
    per_seed = np.stack([d[:, layouts[r]].mean(axis=1) for r in range(resamples)])  # (R, S)
    boot = np.take_along_axis(per_seed, seeds, axis=1).mean(axis=1)  # (R,)
    lo, hi = np.quantile(boot, [(1 - level) / 2, 1 - (1 - level) / 2])
    return {
        "diff": float(d.mean()),
        "ci95": [float(lo), float(hi)],
        "excludes_zero": bool(lo > 0 or hi < 0),
        "resamples": resamples,
    }
