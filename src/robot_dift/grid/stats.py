"""Statistics that can tell arms apart, with the training seed as the unit it is.

    wilson(12, 20)                                  # (0.387, 0.781): the 95% score interval of 12/20
    seed_t_interval([0.1, 0.2, 0.3])                # the headline: t interval over per-seed differences
    holm({"dino": 0.07, "dift": 0.4})               # Holm's step-down over a spec's comparisons
    min_detectable_difference(sd=0.05, seeds=3)     # the smallest difference found with 80% power
    hierarchical_bootstrap(a, b, strata=tasks)      # seeds drawn, then layouts within each drawn seed
    paired_bootstrap(a, b, strata=tasks)            # the layout-crossed bootstrap (second column)

`a`, `b` are success arrays of shape (S, L): S training seeds x L evaluation layouts (episodes over
every task, in the same order for both arms: the same held-out layouts, paired). Seed k fixes data
order and initialisation in every arm, layout l is the same scene, so arm a's seed k pairs with arm
b's seed k and the per-seed paired differences d_k = mean_l(a[k, l] - b[k, l]) are the units.

Why the headline is the t interval over the d_k. A policy is trained once per seed; the layouts
measure that one policy. Both bootstraps below draw whole seeds, but with S = 3 seeds there are
only 10 distinct seed resamples, and a percentile bootstrap over S values is too narrow by about
sqrt((S - 1) / S) and a normal quantile where a t quantile belongs. The t interval on S - 1
degrees of freedom is exact for normal d_k (each d_k is a mean over 150 episodes) and honest about
how little three seeds say: its quantile t_{0.975, 2} = 4.30 against z = 1.96.

    t interval:  mean(d) +- t_{1 - alpha/2, S-1} * sd(d) / sqrt(S)          (sd with ddof 1)
    p value:     2 * (1 - F_{t, S-1}(|mean(d)| / (sd(d) / sqrt(S))))

Holm (1979) over the m comparisons against a spec's reference: sort the p values, p_(1) <= ... <=
p_(m); the j-th is rejected when p_(i) <= alpha / (m - i + 1) for every i <= j. Each comparison's
corrected interval is its t interval at the level Holm tests it at, 1 - alpha / (m - j + 1), so a
difference is marked only when that interval excludes 0 and Holm rejects it.

Minimum detectable difference (MDD) at power 1 - beta for S seeds, two-sided level alpha, from an
observed seed-level sd of the paired differences: the delta at which the paired t test rejects with
probability 1 - beta,

    P(|T'| > t_{1 - alpha/2, S-1}) = 1 - beta,   T' ~ noncentral t(S - 1, delta * sqrt(S) / sd),

solved exactly (scipy's noncentral t); close to (t_{1 - alpha/2, S-1} + t_{1 - beta, S-1}) * sd / sqrt(S).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

Z95 = 1.959963984540054  # the 97.5% standard normal quantile
ALPHA = 0.05  # the family-wise level of a spec's comparisons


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


def _check_level(level: float) -> None:
    if not 0.0 < level < 1.0:
        raise ValueError(f"level={level!r} must be in (0, 1)")


def seed_t_interval(per_seed: Sequence[float], level: float = 0.95) -> dict[str, float | list[float] | int]:
    """The t interval (S - 1 df) of the mean of S per-seed paired differences, and its two-sided p value
    for "no difference". Needs S >= 2 (one seed has no seed-to-seed variance to measure)."""
    from scipy import stats  # lazy: only the report needs scipy

    _check_level(level)
    d = np.asarray(per_seed, dtype=np.float64)
    if d.ndim != 1 or len(d) < 2:
        raise ValueError(f"a seed-level interval needs >= 2 per-seed differences; got {d.tolist()}")
    s = len(d)
    mean = float(d.mean())
    sd = float(d.std(ddof=1))
    if sd < 1e-12:  # float residue of equal differences (0.1 - 0.1 ...): no spread
        sd = 0.0
    se = sd / math.sqrt(s)
    q = float(stats.t.ppf(1 - (1 - level) / 2, df=s - 1))
    if se == 0.0:  # every seed gave the same difference: no spread to test against
        p = 1.0 if abs(mean) < 1e-12 else 0.0
        t = 0.0 if p == 1.0 else math.copysign(math.inf, mean)
    else:
        t = mean / se
        p = float(2 * stats.t.sf(abs(t), df=s - 1))
    return {
        "diff": mean,
        "ci": [mean - q * se, mean + q * se],
        "level": level,
        "df": s - 1,
        "sd": sd,
        "se": se,
        "t": t,
        "p": p,
    }


def holm(pvalues: Mapping[str, float | None], alpha: float = ALPHA, m: int | None = None) -> dict[str, dict]:
    """Holm's step-down test over a family of comparisons, {name: p}; `m` the family's size (default: the
    names given; a comparison without data yet, p None, counts in m and is never rejected).

    Returns {name: {"rank", "m", "level", "p_adjusted", "rejected"}}: `level` = 1 - alpha / (m - rank + 1) is
    the confidence level Holm tests the comparison of that rank at; `p_adjusted` = max over ranks <= its
    own of min(1, (m - i + 1) p_(i)); rejected iff p_adjusted <= alpha."""
    _check_level(1 - alpha)
    m = len(pvalues) if m is None else m
    if m < len(pvalues):
        raise ValueError(f"m={m} is smaller than the {len(pvalues)} comparisons given")
    given = [(p, name) for name, p in pvalues.items() if p is not None]
    order = sorted(given, key=lambda x: x[0])  # stable: ties keep the names' order
    out: dict[str, dict] = {}
    running = 0.0
    for rank, (p, name) in enumerate(order, start=1):
        running = max(running, min(1.0, (m - rank + 1) * p))
        out[name] = {
            "rank": rank,
            "m": m,
            "level": 1 - alpha / (m - rank + 1),
            "p_adjusted": running,
            "rejected": bool(running <= alpha),
        }
    for name, p in pvalues.items():
        if p is None:
            out[name] = {"rank": None, "m": m, "level": None, "p_adjusted": None, "rejected": False}
    return out


def min_detectable_difference(sd: float, seeds: int, alpha: float = ALPHA, power: float = 0.8) -> float:
    """The smallest true paired difference a two-sided paired t test over `seeds` seeds at level `alpha`
    finds with probability `power`, given the seed-level sd of the per-seed differences (module doc)."""
    from scipy import optimize, stats  # lazy: only the report needs scipy

    if seeds < 2:
        raise ValueError(f"seeds={seeds}: a seed-level test needs >= 2 seeds")
    if not sd >= 0 or not math.isfinite(sd):
        raise ValueError(f"sd={sd!r} must be a finite number >= 0")
    _check_level(1 - alpha)
    _check_level(power)
    if sd == 0.0:
        return 0.0
    df = seeds - 1
    crit = stats.t.ppf(1 - alpha / 2, df)

    def power_at(delta: float) -> float:
        nc = delta * math.sqrt(seeds) / sd
        p = float(stats.nct.sf(crit, df, nc) + stats.nct.cdf(-crit, df, nc))
        return 1.0 if math.isnan(p) else p  # scipy's noncentral t gives NaN far in the tail, where power ~ 1

    hi = sd / math.sqrt(seeds) * (crit + stats.t.ppf(power, df))  # the approximation: a starting bracket
    while power_at(hi) < power:
        hi *= 2
    return float(optimize.brentq(lambda x: power_at(x) - power, 0.0, hi, xtol=1e-10))


def _stratified_layouts(rng: np.random.Generator, shape: tuple[int, ...], strata: np.ndarray) -> np.ndarray:
    """Layout indices of `shape` (..., L), each position drawn with replacement from its own stratum."""
    out = np.empty(shape, dtype=np.int64)
    for label in np.unique(strata):
        idx = np.flatnonzero(strata == label)
        out[..., idx] = idx[rng.integers(0, len(idx), size=(*shape[:-1], len(idx)))]
    return out


def _check_pair(a: np.ndarray, b: np.ndarray, strata: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 2 or 0 in a.shape:
        raise ValueError(f"a and b must be (seeds, layouts) arrays of one shape; got {a.shape} and {b.shape}")
    if strata is not None and np.asarray(strata).shape != (a.shape[1],):
        raise ValueError(
            f"strata must have one label per layout ({a.shape[1]}); got shape {np.asarray(strata).shape}"
        )
    return a, b


def hierarchical_bootstrap(
    a: np.ndarray,
    b: np.ndarray,
    resamples: int = 10_000,
    seed: int = 0,
    level: float = 0.95,
    strata: np.ndarray | None = None,
) -> dict[str, float | list[float] | bool | int]:
    """mean(a) - mean(b) with a two-stage percentile-bootstrap interval: S seeds drawn with replacement,
    then, for each drawn seed on its own, its L layouts drawn with replacement (within each stratum when
    `strata` labels the layouts' tasks). A seed-level interval: the seeds' spread enters as it should."""
    _check_level(level)
    a, b = _check_pair(a, b, strata)
    s, n = a.shape
    rng = np.random.default_rng(seed)
    seeds = rng.integers(0, s, size=(resamples, s))  # (R, S)
    if strata is None:
        layouts = rng.integers(0, n, size=(resamples, s, n))  # (R, S, L): fresh layouts per drawn seed
    else:
        layouts = _stratified_layouts(rng, (resamples, s, n), np.asarray(strata))
    d = a - b  # (S, L)
    boot = d[seeds[:, :, None], layouts].mean(axis=(1, 2))  # (R,)
    lo, hi = np.quantile(boot, [(1 - level) / 2, 1 - (1 - level) / 2])
    return {
        "diff": float(d.mean()),
        "ci": [float(lo), float(hi)],
        "level": level,
        "excludes_zero": bool(lo > 0 or hi < 0),
        "resamples": resamples,
    }


def paired_bootstrap(
    a: np.ndarray,
    b: np.ndarray,
    resamples: int = 10_000,
    seed: int = 0,
    level: float = 0.95,
    strata: np.ndarray | None = None,
) -> dict[str, float]:
    """mean(a) - mean(b) with the layout-crossed paired percentile bootstrap: seed indices and one set of
    layout indices drawn with replacement, the same layouts for every drawn seed (seeds x layouts crossed).

    a, b: (S, L) arrays (1 = success). `strata` (L,) labels (e.g. the task of each layout): layouts
    are resampled within each stratum, so every resample keeps each task's share of episodes. With few
    seeds this interval is mostly layout noise (module doc); the report shows it beside the seed-level one.
    """
    a, b = _check_pair(a, b, strata)
    s, n = a.shape
    rng = np.random.default_rng(seed)
    seeds = rng.integers(0, s, size=(resamples, s))  # (R, S)
    if strata is None:
        layouts = rng.integers(0, n, size=(resamples, n))  # (R, L)
    else:
        layouts = _stratified_layouts(rng, (resamples, n), np.asarray(strata))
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
