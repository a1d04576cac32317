"""A grid's results, rebuilt from the records on disk: JSON, tables in the paper's layouts, a forest plot.

They go to `<root>/reports/<spec name>/` (`report_dir`), so specs sharing one root keep one report each.

results.json:
    cells     one row per (arm, task, seed): {"arm", "task", "seed", "successes", "episodes",
              "rate", "ci95": [lo, hi]} (Wilson)
    arm_task  per (arm, task): the pooled rate over the arm's complete seeds (those with every task's
              cell complete; before any is, the task's own cells) and its Wilson interval, and the mean
              and standard deviation of the per-seed rates
    arms      per arm: the task-weighted average and the contact-sensitive average (buttons +
              insertion, as Table 1 / Table S3 define it), and the paired difference from the
              reference arm with a bootstrap 95% interval over seeds and layouts (stratified by
              task) - on the average and on the contact-sensitive average; `seed_averages` (the
              average of each seed whose cells are all complete) and their standard deviation, and
              under `vs_reference` each paired seed's own difference (`per_seed`) and their
              standard deviation (`per_seed_std`; both deviations ddof 1, null below 2 seeds)
results.md: the Table 1 layout (arms as columns, tasks / categories as rows), the Table 2
layout (arms as rows, the difference from the reference with its interval; ** marks a difference
whose interval excludes 0) and a per-seed table (each seed's average and its difference from the
reference on that seed). forest.png: each arm's difference with its interval.
Only complete cells count; incomplete ones are listed. No number here is written by hand.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from robot_dift.eval.records import read_records
from robot_dift.grid.plan import GridPlan
from robot_dift.grid.stats import paired_bootstrap, wilson
from robot_dift.io_utils import write_json_atomic, write_text_atomic
from robot_dift.sim.suites import CONTACT_SENSITIVE_CATEGORIES, task_category

# bench latency rows of each encoder (robot-dift bench latency), for the latency column. The clean
# Teacher is the fresh Student (the same U-Net at t = 261), so it costs what Robot-DIFT costs.
LATENCY_ROWS = {
    "robot-dift": "robot_dift",
    "dift-clean": "robot_dift",
    "dinov2": "dinov2_b14",
    "robot-dino": "dinov2_b14",
    "clip": "clip_b16",
    "siglip": "siglip_b16",
    "resnet18-gn": "resnet18_gn",
}


def latency_row(encoder: str, options: dict) -> str | None:
    """The `bench latency` row that times this encoder's backbone (raw DIFT by its ensemble size; the
    Robot-DIFT family with `latent_encoder = "tiny"` by the fast-latent row)."""
    if encoder == "dift":
        return f"dift_n{options.get('ensemble_size', 1)}"
    if options.get("latent_encoder") == "tiny" and encoder == "robot-dift":
        return "robot_dift_tiny_latents"
    return LATENCY_ROWS.get(encoder)


def _cell_folders(plan: GridPlan) -> dict[tuple[str, str, int], Path]:
    return {cell: job.out(plan.root) for job in plan.jobs.values() for cell in job.cells}


def _cell_records(folder: Path, task: str, plan: GridPlan) -> list[dict] | None:
    if not (folder / "results.json").is_file():
        return None
    wanted = plan.spec.eval.episodes
    recs = [r for r in read_records(folder) if r["task"] == task and r["episode"] < wanted]
    return sorted(recs, key=lambda r: r["episode"]) if len(recs) == wanted else None


def collect(plan: GridPlan, latency: dict | None = None, resamples: int = 10_000) -> dict[str, Any]:
    spec = plan.spec
    tasks = spec.target_tasks
    cells, missing = [], []
    success: dict[tuple[str, str, int], np.ndarray] = {}
    folders = _cell_folders(plan)
    for arm in spec.arms:
        for seed in spec.seeds:
            for task in tasks:
                recs = _cell_records(folders[(arm.name, task, seed)], task, plan)
                if recs is None:
                    missing.append({"arm": arm.name, "task": task, "seed": seed})
                    continue
                s = np.array([bool(r["success"]) for r in recs])
                success[(arm.name, task, seed)] = s
                k, n = int(s.sum()), len(s)
                cells.append(
                    {
                        "arm": arm.name,
                        "task": task,
                        "seed": seed,
                        "successes": k,
                        "episodes": n,
                        "rate": k / n,
                        "ci95": list(wilson(k, n)),
                    }
                )
    arm_task, arms = [], {}
    contact_tasks = [t for t in tasks if task_category(t) in CONTACT_SENSITIVE_CATEGORIES]
    for arm in spec.arms:
        rates = {}
        # pool the seeds whose cells are all complete, so that every task's rate (and the average) counts
        # the same seeds; before any seed is complete, each task's rows show the cells it has, no average
        complete_seeds = [s for s in spec.seeds if all((arm.name, t, s) in success for t in tasks)]
        for task in tasks:
            pooled = complete_seeds or [s for s in spec.seeds if (arm.name, task, s) in success]
            per_seed = [success[(arm.name, task, s)] for s in pooled]
            if not per_seed:
                continue
            k, n = int(sum(x.sum() for x in per_seed)), int(sum(len(x) for x in per_seed))
            seed_rates = [float(x.mean()) for x in per_seed]
            rates[task] = k / n
            arm_task.append(
                {
                    "arm": arm.name,
                    "task": task,
                    "seeds": len(per_seed),
                    "successes": k,
                    "episodes": n,
                    "rate": k / n,
                    "ci95": list(wilson(k, n)),
                    "seed_mean": float(np.mean(seed_rates)),
                    "seed_std": float(np.std(seed_rates, ddof=1)) if len(seed_rates) > 1 else None,
                }
            )
        complete = bool(complete_seeds)
        seed_avg = {
            str(s): float(np.mean([success[(arm.name, t, s)].mean() for t in tasks])) for s in complete_seeds
        }
        arms[arm.name] = {
            "encoder": arm.encoder,
            "readout": arm.readout,
            "stage1": arm.stage1,
            "training": arm.training,
            "tasks_complete": complete,
            "average": float(np.mean(list(rates.values()))) if complete else None,
            "contact_sensitive_average": float(np.mean([rates[t] for t in contact_tasks]))
            if complete and contact_tasks
            else None,
            "seed_averages": seed_avg,
            "seed_average_std": float(np.std(list(seed_avg.values()), ddof=1)) if len(seed_avg) > 1 else None,
        }
        if latency is not None:
            row = latency_row(arm.encoder, arm.encoder_options)
            arms[arm.name]["latency_ms"] = latency.get(row) if row else None
            arms[arm.name]["latency_row"] = row
    ref = spec.reference
    for arm in spec.arms:
        if ref is None or arm.name == ref:
            continue
        arms[arm.name]["vs_reference"] = _paired(
            success, arm.name, ref, spec.seeds, tasks, contact_tasks, resamples
        )
    return {
        "grid": spec.name,
        "reference": ref,
        "tasks": list(tasks),
        "contact_sensitive_tasks": contact_tasks,
        "seeds": list(spec.seeds),
        "episodes_per_cell": spec.eval.episodes,
        "cells": cells,
        "arm_task": arm_task,
        "arms": arms,
        "missing_cells": missing,
    }


def _paired(success, a: str, b: str, seeds, tasks, contact_tasks, resamples: int) -> dict[str, Any]:
    both = [s for s in seeds if all((x, t, s) in success for x in (a, b) for t in tasks)]
    if not both:
        return {"seeds": 0, "note": "no seed is complete for both arms yet"}
    out: dict[str, Any] = {"seeds": len(both)}
    for key, subset in (("average", tasks), ("contact_sensitive_average", contact_tasks)):
        if not subset:
            continue
        xa = np.stack([np.concatenate([success[(a, t, s)] for t in subset]) for s in both])  # (S, L)
        xb = np.stack([np.concatenate([success[(b, t, s)] for t in subset]) for s in both])
        strata = np.concatenate([[t] * len(success[(a, t, both[0])]) for t in subset])
        out[key] = paired_bootstrap(xa, xb, resamples=resamples, strata=strata)
        # each seed's own difference (task-weighted, as the pooled one): does its sign hold across seeds?
        per_seed = {
            str(s): float(np.mean([success[(a, t, s)].mean() - success[(b, t, s)].mean() for t in subset]))
            for s in both
        }
        out[key]["per_seed"] = per_seed
        out[key]["per_seed_std"] = float(np.std(list(per_seed.values()), ddof=1)) if len(both) > 1 else None
    return out


def _fmt(x: float | None) -> str:
    return "-" if x is None else f"{x:.2f}"


def markdown(result: dict) -> str:
    tasks, arms = result["tasks"], result["arms"]
    names = list(arms)
    rate = {(r["arm"], r["task"]): r for r in result["arm_task"]}
    lines = [
        f"# Grid {result['grid']}: success rates",
        "",
        f"{len(result['seeds'])} training seeds in the spec x {result['episodes_per_cell']} held-out layouts per "
        f"task (the same layouts for every arm). Pooled rate [Wilson 95%] over the seeds complete so far (row "
        f"'seeds counted'); reference arm: {result['reference']}.",
        "",
        "## Table 1 layout (arms as columns)",
        "",
        "| task | " + " | ".join(names) + " |",
        "|---|" + "---|" * len(names),
    ]
    for task in tasks:
        row = [
            f"{_fmt(rate[(n, task)]['rate'])} [{rate[(n, task)]['ci95'][0]:.2f}, {rate[(n, task)]['ci95'][1]:.2f}]"
            if (n, task) in rate
            else "-"
            for n in names
        ]
        lines.append(f"| {task} ({task_category(task)}) | " + " | ".join(row) + " |")
    counted = {n: max((r["seeds"] for r in result["arm_task"] if r["arm"] == n), default=0) for n in names}
    lines.append("| seeds counted | " + " | ".join(str(counted[n]) for n in names) + " |")
    lines.append("| **Average** | " + " | ".join(_fmt(arms[n]["average"]) for n in names) + " |")
    lines.append(
        "| **Contact-sensitive average** | "
        + " | ".join(_fmt(arms[n]["contact_sensitive_average"]) for n in names)
        + " |"
    )
    if any("latency_ms" in arms[n] for n in names):
        ms = [arms[n].get("latency_ms") for n in names]
        lines.append(
            "| backbone latency (ms) | " + " | ".join("-" if m is None else f"{m:.0f}" for m in ms) + " |"
        )
        rows = ", ".join(f"{n}: {arms[n].get('latency_row') or 'none'}" for n in names)
        lines += [
            "",
            f"Backbone latency: the 2-view `bench latency` row of each arm, best precision, process CPU time"
            f" for single-threaded CPU runs ({rows}; '-': the row is not in the given files).",
        ]
    lines += [
        "",
        "## Table 2 layout (difference from the reference, paired bootstrap 95% over seeds and layouts)",
        "",
        "| arm | encoder | readout | stage I | training | paired seeds | average | diff [95%] | contact avg "
        "| diff [95%] |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for n in names:
        a = arms[n]
        cols = []
        for key in ("average", "contact_sensitive_average"):
            d = a.get("vs_reference", {}).get(key)
            if d is None:
                cols.append("-")
            else:
                mark = "**" if d["excludes_zero"] else ""
                cols.append(f"{mark}{format_diff(d)}{mark}")
        lines.append(
            f"| {n} | {a['encoder']} | {a['readout']} | {a['stage1']} | {a['training']} | "
            f"{a.get('vs_reference', {}).get('seeds', '-')} | {_fmt(a['average'])} | "
            f"{cols[0]} | {_fmt(a['contact_sensitive_average'])} | {cols[1]} |"
        )
    lines += per_seed_table(result)
    if result["missing_cells"]:
        lines += ["", f"{len(result['missing_cells'])} cells not complete yet (not counted)."]
    return "\n".join(lines) + "\n"


def per_seed_table(result: dict, min_seeds: int = 1) -> list[str]:
    """Markdown rows: each arm's average per training seed, with its difference from the reference on that
    seed in brackets; the standard deviation (ddof 1) of the arm's seed averages, and of its paired
    per-seed differences - the seed spread a pooled difference has to stand out from. Empty until some arm
    has `min_seeds` complete seeds."""
    arms, seeds = result["arms"], [str(s) for s in result["seeds"]]
    if not any(len(a.get("seed_averages") or {}) >= min_seeds for a in arms.values()):
        return []
    lines = [
        "",
        "## Per training seed (average; in brackets its difference from the reference on that seed)",
        "",
        "| arm | "
        + " | ".join(f"seed {s}" for s in seeds)
        + " | std of the average | std of the difference |",
        "|---|" + "---|" * (len(seeds) + 2),
    ]
    for n, a in arms.items():
        per = a.get("seed_averages") or {}
        d = (a.get("vs_reference") or {}).get("average") or {}
        diffs = d.get("per_seed", {})
        cols = [
            "-" if s not in per else f"{per[s]:.2f}" + (f" ({_signed(diffs[s])})" if s in diffs else "")
            for s in seeds
        ]
        lines.append(
            f"| {n} | "
            + " | ".join(cols)
            + f" | {_fmt(a.get('seed_average_std'))} | {_fmt(d.get('per_seed_std'))} |"
        )
    return lines


def format_diff(d: dict) -> str:
    """A `vs_reference` entry as the tables print it: "+0.05 [-0.01, +0.11]"."""
    return f"{_signed(d['diff'])} [{_signed(d['ci95'][0])}, {_signed(d['ci95'][1])}]"


def _signed(x: float) -> str:
    """+0.05 / -0.05; a difference that is 0 up to float residue prints as +0.00, not -0.00."""
    return f"{round(x, 12) + 0.0:+.2f}"


def forest_plot(result: dict, path: Path) -> None:
    import matplotlib  # lazy: heavy dependency (matplotlib), plotting only

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # lazy: heavy dependency (matplotlib), plotting only

    rows = [
        (n, a["vs_reference"])
        for n, a in result["arms"].items()
        if "vs_reference" in a and "average" in a["vs_reference"]
    ]
    fig, axes = plt.subplots(1, 2, figsize=(11, 0.5 * max(len(rows), 2) + 1.5), sharey=True)
    for ax, key, title in zip(
        axes, ("average", "contact_sensitive_average"), ("average", "contact-sensitive average"), strict=True
    ):
        for i, (_, d) in enumerate(rows):
            if key not in d:
                continue
            lo, hi = d[key]["ci95"]
            color = "tab:red" if d[key]["excludes_zero"] else "tab:gray"
            ax.plot([lo, hi], [i, i], color=color, lw=2)
            ax.plot(d[key]["diff"], i, "o", color=color)
        ax.axvline(0, color="k", lw=0.8)
        ax.set_title(f"{title}: difference from {result['reference']}")
        ax.set_xlabel("success-rate difference (paired bootstrap 95%)")
    axes[0].set_yticks(range(len(rows)), [n for n, _ in rows])
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def report_dir(plan: GridPlan) -> Path:
    """Where a spec's report goes: one folder per spec, since several specs may share a root."""
    return plan.root / "reports" / plan.spec.name


def read_latency(files: str | Sequence[str] | None) -> dict[str, float] | None:
    """{bench row: ms} from `robot-dift bench latency` JSONs: the 2-view rows, at the best (smallest)
    median over precisions and files (None: no latency column). A single-threaded CPU run gives its
    rows' process CPU time (`cpu_median_ms`), which a machine shared with other jobs does not inflate;
    any other run gives the wall-clock median."""
    if not files:
        return None
    latency: dict[str, float] = {}
    for file in [files] if isinstance(files, str) else files:
        data = json.loads(Path(file).read_text())
        records = data.get("records") if isinstance(data, dict) else None
        if not isinstance(records, list):
            raise ValueError(f"--latency {file}: not a `robot-dift bench latency` JSON (no 'records' list)")
        config = data.get("config") or {}
        key = "cpu_median_ms" if config.get("threads") == 1 and config.get("device") == "cpu" else "median_ms"
        for r in records:
            ms = r.get(key, r.get("median_ms"))
            if r.get("views") == 2 and ms is not None:
                latency[r["model"]] = min(latency.get(r["model"], float("inf")), ms)
    return latency


def write_report(
    plan: GridPlan, latency: dict[str, float] | None = None, out: str | Path | None = None
) -> dict:
    """Rebuild the spec's report from the records; `latency`: `read_latency`'s rows (None: no column);
    `out`: the folder to write it to (default `report_dir(plan)`, which a running grid rewrites after
    every cell)."""
    result = collect(plan, latency)
    out = report_dir(plan) if out is None else Path(out)
    write_json_atomic(out / "results.json", result)
    write_text_atomic(out / "results.md", markdown(result))
    forest_plot(result, out / "forest.png")
    return result
