"""Does a diagnostic predict closed-loop success? Spearman rank correlation across arms (encoders).

    spearman({"pixels": 0.31, "random": 0.12, "robot_dift": 0.55},        # metric per arm
             {"pixels": 0.40, "random": 0.05, "robot_dift": 0.70})        # success rate per arm
    -> {"rho": 1.0, "n": 3, "p_value": 0.333, "p_method": "exact", "note": "n = 3 < 4: ...", ...}

    correlate_grid("runs/grid", "runs/diag", {"robot-dift": ["backbone:backbone_ema"], ...})
    robot-dift diagnose correlate --grid runs/grid/reports/cpu-table1 --diagnostics runs/diag --map robot-dift=backbone:backbone_ema ...

A comparison grid's `results.json` holds `cells: [{"arm", "task", "seed", "successes", "episodes",
"rate", "ci95"}]`; a diagnostics folder holds `KIND.json` files (`robot-dift diagnose KIND|all`).
Arms and diagnostic sources are named differently, so the mapping ARM -> source name(s) is
explicit (several sources of one arm, e.g. one policy per training seed: their metric is averaged).
Per kind, each arm's success is pooled over the grid cells on that kind's own tasks (all seeds):
sum(successes) / sum(episodes). Then for every numeric metric of the encoder entries (the primary
map's; "maps" and per-task tables are not correlated), Spearman's rho across the arms that have both.

Ranks with ties averaged (the usual Spearman convention), rho = Pearson correlation of the ranks.
The two-sided p-value is exact for n <= 9 arms (all n! orderings of the success ranks against the
metric ranks, ties kept), else the t approximation (n - 2 degrees of freedom; scipy when
installed, else 20000 seeded random orderings). A sweep has a handful of arms: at n = 3 rho can
only be +-1 or +-0.5 and no p falls below 1/3, so n < 4 is flagged as meaningless; read rho with n.
The sign is not a verdict by itself: for errors and background change, lower is better.
"""

from __future__ import annotations

import itertools
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from robot_dift.records import results_json

EXACT_MAX_N = 9  # 9! = 362880 orderings
MIN_MEANINGFUL_N = 4
SKIP_KEYS = {"maps", "tasks", "notes", "primary_map", "matrices"}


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


def _pearson_rows(x: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """Pearson correlation of x (n,) with every row of ys (m, n)."""
    xc = x - x.mean()
    yc = ys - ys.mean(axis=-1, keepdims=True)
    return (yc @ xc) / (np.linalg.norm(xc) * np.linalg.norm(yc, axis=-1))


def permutation_p(x: np.ndarray, y: np.ndarray, rho: float) -> tuple[float, str]:
    """Two-sided p of |rho| under exchangeability: exact over all orderings of y (n <= EXACT_MAX_N),
    else the t approximation (scipy) or 20000 seeded random orderings."""
    n = len(x)
    tol = 1e-12
    if n <= EXACT_MAX_N:
        perms = np.array(list(itertools.permutations(y)))  # (n!, n)
        return float(np.mean(np.abs(_pearson_rows(x, perms)) >= abs(rho) - tol)), "exact"
    if abs(rho) < 1.0:
        try:
            from scipy import stats  # the t distribution's tail only; not a project dependency
        except ImportError:
            pass
        else:
            t = rho * math.sqrt((n - 2) / (1 - rho**2))
            return float(2 * stats.t.sf(abs(t), n - 2)), "t approximation"
    rng = np.random.default_rng(0)
    perms = np.stack([rng.permutation(y) for _ in range(20000)])
    hits = np.sum(np.abs(_pearson_rows(x, perms)) >= abs(rho) - tol)
    return float((hits + 1) / (len(perms) + 1)), "20000 random orderings"


def small_n_note(n: int) -> str | None:
    if n < MIN_MEANINGFUL_N:
        return (
            f"n = {n} < {MIN_MEANINGFUL_N}: rho takes only a few values and the smallest two-sided p is "
            f"{2 / math.factorial(n):.2f}; meaningless"
        )
    return None


def spearman(metric: Mapping[str, float], success: Mapping[str, float]) -> dict[str, Any]:
    """Spearman's rho between a per-arm metric and per-arm success over the arms both name (finite values).

    Never raises for too few arms or ties: rho / p_value are then None and "note" says why."""
    arms = [
        a
        for a in metric
        if a in success
        and metric[a] is not None
        and success[a] is not None
        and math.isfinite(metric[a])
        and math.isfinite(success[a])
    ]
    ignored = sorted((set(metric) | set(success)) - set(arms))
    out: dict[str, Any] = {
        "rho": None,
        "p_value": None,
        "p_method": None,
        "n": len(arms),
        "arms": arms,
        "ignored_arms": ignored,
        "note": None,
    }
    if len(arms) < 3:
        out["note"] = f"n = {len(arms)} < 3 arms with both values: no correlation"
        return out
    x = rankdata([metric[a] for a in arms])
    y = rankdata([success[a] for a in arms])
    if x.std() == 0 or y.std() == 0:
        out["note"] = f"every arm ties on {'the metric' if x.std() == 0 else 'success'}: rho is undefined"
        return out
    rho = float(np.clip(_pearson_rows(x, y[None])[0], -1.0, 1.0))
    p, method = permutation_p(x, y, rho)
    out.update(rho=rho, p_value=p, p_method=method, note=small_n_note(len(arms)))
    return out


# ---------------------------------------------------------------------------- reading the inputs


def read_grid(grid: str | Path) -> list[dict[str, Any]]:
    """The cells of a comparison grid (DIR/results.json or the file itself)."""
    file = results_json(grid, "a comparison grid")
    data = json.loads(file.read_text())
    cells = data.get("cells") if isinstance(data, Mapping) else None
    if not isinstance(cells, list):
        raise ValueError(f"{file}: expected {{'cells': [...]}}")
    for i, c in enumerate(cells):
        missing = [k for k in ("arm", "task", "successes", "episodes") if k not in c]
        if missing:
            raise ValueError(f"{file}: cell {i} lacks {missing}")
    return cells


def arm_success(cells: Sequence[Mapping[str, Any]], tasks: Sequence[str] | None = None) -> dict[str, dict]:
    """{arm: {"rate", "successes", "episodes", "cells", "tasks"}} pooled over the cells on `tasks` (None: all)."""
    out: dict[str, dict] = {}
    for c in cells:
        if tasks is not None and c["task"] not in tasks:
            continue
        row = out.setdefault(c["arm"], {"successes": 0, "episodes": 0, "cells": 0, "tasks": []})
        row["successes"] += int(c["successes"])
        row["episodes"] += int(c["episodes"])
        row["cells"] += 1
        if c["task"] not in row["tasks"]:
            row["tasks"].append(c["task"])
    for row in out.values():
        row["rate"] = row["successes"] / row["episodes"] if row["episodes"] else float("nan")
    return out


def read_diagnostics(folder: str | Path) -> dict[str, dict]:
    """{kind: KIND.json} of a diagnostics folder (files whose JSON has "kind" and "encoders")."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: no diagnostics folder")
    out = {}
    for file in sorted(folder.glob("*.json")):
        try:
            data = json.loads(file.read_text())
        except json.JSONDecodeError:
            continue
        if isinstance(data, Mapping) and "kind" in data and "encoders" in data:
            out[data["kind"]] = data
    if not out:
        raise FileNotFoundError(f"{folder}: no KIND.json diagnostics (run `robot-dift diagnose all`)")
    return out


def entry_metrics(entry: Mapping[str, Any]) -> dict[str, float]:
    """The numeric top-level metrics of an encoder entry (its primary map's)."""
    return {
        k: float(v)
        for k, v in entry.items()
        if k not in SKIP_KEYS and isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
    }


def parse_mapping(items: Sequence[str]) -> dict[str, list[str]]:
    """['ARM=SOURCE', ...] -> {arm: [source, ...]} (an arm may repeat: its sources are averaged)."""
    out: dict[str, list[str]] = {}
    for item in items:
        arm, sep, source = item.partition("=")
        if not sep or not arm or not source:
            raise ValueError(
                f"--map {item!r}: write ARM=SOURCE (the grid's arm = a diagnostics encoder name)"
            )
        out.setdefault(arm, []).append(source)
    return out


# ---------------------------------------------------------------------------- the report


def correlate_grid(
    grid: str | Path,
    diagnostics: str | Path,
    mapping: Mapping[str, Sequence[str]],
    tasks: str = "same",
) -> dict[str, Any]:
    """Spearman rho (with n, p, a note) of every diagnostic metric against closed-loop success across arms.

    tasks: "same" pools each arm's success over the grid cells on the kind's own tasks; "all"
    over every cell. Returns {"grid", "diagnostics", "mapping", "tasks", "kinds": {kind: {"tasks",
    "success": {arm: ...}, "metrics": {metric: spearman(...) + "values"}}}, "rows": [flat rows], "notes"}.
    """
    if tasks not in ("same", "all"):
        raise ValueError(f"tasks={tasks!r}: 'same' (the diagnostics' tasks) or 'all' (every grid cell)")
    mapping = {arm: list(sources) for arm, sources in mapping.items()}
    if not mapping:
        raise ValueError("give the arm -> source mapping (--map ARM=SOURCE, one per arm)")
    cells = read_grid(grid)
    grid_arms = sorted({c["arm"] for c in cells})
    unknown = [a for a in mapping if a not in grid_arms]
    if unknown:
        raise ValueError(f"arms {unknown} are not in the grid; it has {', '.join(grid_arms)}")
    results = read_diagnostics(diagnostics)
    report: dict[str, Any] = {
        "grid": str(results_json(grid, "a comparison grid")),
        "diagnostics": str(diagnostics),
        "mapping": mapping,
        "tasks": tasks,
        "kinds": {},
        "rows": [],
        "notes": [],
    }
    for kind, result in results.items():
        kind_tasks = list(result.get("config", {}).get("tasks", []))
        success = arm_success(cells, kind_tasks if tasks == "same" else None)
        if tasks == "same" and not any(a in success for a in mapping):
            grid_tasks = sorted({c["task"] for c in cells})
            raise ValueError(
                f"{kind}: the grid has no cells on the diagnostics' tasks {kind_tasks} (grid tasks: "
                f"{', '.join(grid_tasks)}); pass tasks='all' (--tasks all) to pool every cell"
            )
        encoders = result["encoders"]
        values: dict[str, dict[str, float]] = {}  # metric -> arm -> value (mean over the arm's sources)
        missing: dict[str, list[str]] = {}
        for arm, sources in mapping.items():
            present = [s for s in sources if s in encoders]
            if len(present) < len(sources):
                missing[arm] = [s for s in sources if s not in encoders]
            per_source = [entry_metrics(encoders[s]) for s in present]
            for metric in dict.fromkeys(k for m in per_source for k in m):
                vals = [m[metric] for m in per_source if metric in m]
                values.setdefault(metric, {})[arm] = float(np.mean(vals))
        rates = {arm: success[arm]["rate"] for arm in mapping if arm in success}
        kind_report = {
            "tasks": kind_tasks if tasks == "same" else "all",
            "success": {arm: success[arm] for arm in mapping if arm in success},
            "missing_sources": missing,
            "metrics": {},
        }
        for metric, per_arm in values.items():
            row = {**spearman(per_arm, rates), "values": per_arm}
            kind_report["metrics"][metric] = row
            report["rows"].append({"kind": kind, "metric": metric, **row})
        report["kinds"][kind] = kind_report
        for arm, srcs in missing.items():
            report["notes"].append(
                f"{kind}: arm {arm}: sources {srcs} not in {kind}.json (it has {', '.join(encoders)})"
            )
    return report


def _f(x, digits: int = 3) -> str:
    return "–" if x is None else f"{x:.{digits}f}"


def correlation_markdown(report: Mapping[str, Any]) -> str:
    """One table: kind, metric, rho, p, n, note; then each kind's success per arm."""
    lines = [
        "# Diagnostics vs closed-loop success",
        "",
        f"Grid {report['grid']}; diagnostics {report['diagnostics']}; success pooled over "
        f"{'each kind' + chr(39) + 's own tasks' if report['tasks'] == 'same' else 'every grid cell'}.",
        "Spearman rho across arms; two-sided p (exact for n <= 9). Lower is better for errors / "
        "background change, so read the sign per metric.",
        "",
        "| kind | metric | rho | p | n | note |",
        "|---|---|---|---|---|---|",
    ]
    for r in report["rows"]:
        lines.append(
            f"| {r['kind']} | {r['metric']} | {_f(r['rho'])} | {_f(r['p_value'])} | {r['n']} | {r['note'] or ''} |"
        )
    lines.append("")
    for kind, k in report["kinds"].items():
        rates = ", ".join(
            f"{arm} {s['rate']:.3f} ({s['successes']}/{s['episodes']})" for arm, s in k["success"].items()
        )
        lines.append(
            f"- {kind} success ({k['tasks'] if isinstance(k['tasks'], str) else ', '.join(k['tasks'])}): {rates}"
        )
    lines += [f"- {n}" for n in report["notes"]]
    return "\n".join(lines) + "\n"
