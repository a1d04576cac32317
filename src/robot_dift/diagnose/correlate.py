"""Does a diagnostic predict closed-loop success? Spearman rank correlation across arms (encoders).

    spearman({"pixels": 0.31, "random": 0.12, "robot_dift": 0.55},        # metric per arm
             {"pixels": 0.40, "random": 0.05, "robot_dift": 0.70})        # success rate per arm
    -> {"rho": 1.0, "n": 3, "arms": [...], "p_value": ...}

Pure numpy: ranks with ties averaged (the usual Spearman convention), rho = Pearson correlation of
the ranks. The two-sided p-value uses the t approximation (n - 2 degrees of freedom), which is
rough for the handful of arms a sweep has (None without scipy); read rho with n beside it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np


def rankdata(values) -> np.ndarray:
    """Ranks 1..n of `values`, ties given the mean of the ranks they span."""
    x = np.asarray(values, dtype=np.float64)
    order = np.argsort(x, kind="stable")
    ranks = np.empty(len(x))
    ranks[order] = np.arange(1, len(x) + 1)
    for v in np.unique(x):
        tie = x == v
        ranks[tie] = ranks[tie].mean()
    return ranks


def spearman(metric: Mapping[str, float], success: Mapping[str, float]) -> dict:
    """Spearman's rho between a per-arm metric and per-arm success over the arms both name."""
    arms = [a for a in metric if a in success]
    missing = sorted(set(metric) ^ set(success))
    if len(arms) < 3:
        raise ValueError(f"Spearman correlation needs >= 3 arms in both mappings; shared: {arms}")
    x = rankdata([metric[a] for a in arms])
    y = rankdata([success[a] for a in arms])
    if x.std() == 0 or y.std() == 0:
        raise ValueError("Spearman correlation is undefined when every arm ties on one side")
    rho = float(np.corrcoef(x, y)[0, 1])
    n = len(arms)
    p: float | None
    if abs(rho) >= 1.0:
        p = 0.0
    else:
        try:
            from scipy import stats  # only for the t distribution's tail; not a project dependency
        except ImportError:
            p = None
        else:
            t = rho * math.sqrt((n - 2) / (1 - rho**2))
            p = float(2 * stats.t.sf(abs(t), n - 2))
    return {"rho": rho, "p_value": p, "n": n, "arms": arms, "ignored_arms": missing}
