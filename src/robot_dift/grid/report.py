"""A grid's results, rebuilt from the records on disk: JSON, tables in the paper's layouts, a forest plot.

They go to `<root>/reports/<spec name>/` (`report_dir`), so specs sharing one root keep one report each.

results.json:
    cells     one row per (arm, task, seed): {"arm", "task", "seed", "successes", "episodes",
              "rate", "ci95": [lo, hi]} (Wilson)
    arm_task  per (arm, task): the pooled rate over the arm's complete seeds (those with every task's
              cell complete; before any is, the task's own cells) and its Wilson interval, and the mean
              and standard deviation of the per-seed rates
    arms      per arm: the task-weighted average and the contact-sensitive average (buttons +
              insertion, as Table 1 / Table S3 define it); `seed_averages` (the average of each seed
              whose cells are all complete) and their standard deviation; and `vs_reference`, the paired
              difference from the reference arm on the average and on the contact-sensitive average:
              `diff`, each paired seed's own difference (`per_seed`, their `per_seed_std`; ddof 1, null
              below 2 seeds), `seed_t` (the t interval over the per-seed differences, 95%, with its p),
              `holm` (rank, level, adjusted p over the spec's comparisons), `headline` (the t interval at
              Holm's level: the one the tables print), `marked` (Holm rejects and the headline excludes
              0), `hierarchical_bootstrap` (seeds, then layouts within each drawn seed),
              `layout_crossed_bootstrap` (seeds and one set of layouts, the interval printed before
              2026-12-22), `mdd80` (the minimum detectable difference at 80% power, grid/stats.py)
    statistics  the family: alpha, the number of comparisons, the spec's seeds, the pooled seed-level
              sd and the spec's MDD at 80% power on each average
    targets   the spec's [[targets]]: each comparison (Holm over the targets), resolved or not, and
              whether the target is met (`status`: "met", "not met", or "pending" while it is not met and
              a comparison it needs has fewer paired seeds than the spec: "not met" is final)
results.md: the Table 1 layout (arms as columns, tasks / categories as rows), the Table 2 layout
(arms as rows, the difference from the reference with its headline interval and the layout-crossed
bootstrap beside it; ** marks a marked difference), the seed-level statistics, the targets, and a
per-seed table (each seed's average and its difference from the reference on that seed).
forest.png: each arm's difference with its headline interval (thick) and the layout-crossed one (thin).
Only complete cells count; incomplete ones are listed. No number here is written by hand.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from robot_dift.encoders.registry import get_spec
from robot_dift.eval.records import read_records
from robot_dift.grid.plan import GridPlan
from robot_dift.grid.stats import (
    ALPHA,
    hierarchical_bootstrap,
    holm,
    min_detectable_difference,
    paired_bootstrap,
    seed_t_interval,
    wilson,
)
from robot_dift.io_utils import write_json_atomic, write_text_atomic
from robot_dift.sim.suites import CONTACT_SENSITIVE_CATEGORIES, task_category


def latency_row(encoder: str, options: dict) -> str | None:
    """The `bench latency` row that times this encoder's backbone with these options, as its registry
    entry declares it (`EncoderSpec.bench_row`: raw DIFT by its ensemble size, Robot-DIFT with
    `latent_encoder = "tiny"` by the fast-latent row); None when the bench times none."""
    return get_spec(encoder).latency_row(options)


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
    compared = [a.name for a in spec.arms if ref is not None and a.name != ref]
    for name in compared:
        arms[name]["vs_reference"] = _paired(success, name, ref, spec.seeds, tasks, contact_tasks, resamples)
    statistics = _correct(
        {name: arms[name]["vs_reference"] for name in compared}, len(spec.seeds), bool(contact_tasks)
    )
    targets = _targets(spec, success, tasks, contact_tasks, resamples)
    return {
        "grid": spec.name,
        "reference": ref,
        "tasks": list(tasks),
        "contact_sensitive_tasks": contact_tasks,
        "seeds": list(spec.seeds),
        "episodes_per_cell": spec.eval.episodes,
        "statistics": statistics,
        "cells": cells,
        "arm_task": arm_task,
        "arms": arms,
        "targets": targets,
        "missing_cells": missing,
    }


HEADLINE = "seed_t_holm"
STATISTICS_NOTE = (
    "headline: the t interval (S - 1 df) over the per-seed paired differences, at the level Holm's step-down "
    "tests it at over the comparisons of its family (the arms against the reference; a spec's targets); a "
    "difference is marked only when that interval excludes 0 and Holm rejects. seed_t: the same t interval "
    "at 95%, uncorrected. hierarchical_bootstrap: seeds drawn, then layouts within each drawn seed (within "
    "task). layout_crossed_bootstrap: seeds and one set of layouts drawn, crossed (the report's interval "
    "before 2026-12-22; with few seeds mostly layout noise). mdd80: the smallest true difference the paired "
    "t test over the spec's seeds finds with 80% power at level alpha / m (Holm's first step), from the "
    "observed seed-level sd (grid/stats.py)."
)


def _paired(success, a: str, b: str, seeds, tasks, contact_tasks, resamples: int) -> dict[str, Any]:
    """arm a minus arm b over the seeds both have complete: per-seed differences, the seed-level t interval
    (uncorrected; `_correct` adds Holm), the hierarchical and the layout-crossed bootstraps."""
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
        # each seed's own difference (task-weighted, as the pooled one): the unit of the headline interval
        per_seed = {
            str(s): float(np.mean([success[(a, t, s)].mean() - success[(b, t, s)].mean() for t in subset]))
            for s in both
        }
        crossed = paired_bootstrap(xa, xb, resamples=resamples, strata=strata)
        entry: dict[str, Any] = {
            "diff": crossed["diff"],
            "per_seed": per_seed,
            "per_seed_std": float(np.std(list(per_seed.values()), ddof=1)) if len(both) > 1 else None,
            "seed_t": seed_t_interval(list(per_seed.values())) if len(both) > 1 else None,
            "hierarchical_bootstrap": hierarchical_bootstrap(xa, xb, resamples=resamples, strata=strata),
            "layout_crossed_bootstrap": {
                "ci": crossed["ci95"],
                "level": 0.95,
                "excludes_zero": crossed["excludes_zero"],
                "resamples": crossed["resamples"],
            },
        }
        out[key] = entry
    return out


def _correct(comparisons: dict[str, dict], spec_seeds: int, contact: bool, alpha: float = ALPHA) -> dict:
    """Holm over one family of comparisons ({name: `_paired` output}), per average: each entry gains
    `holm` (its rank, level and adjusted p), `headline` (the t interval at Holm's level for it), `marked`
    and `mdd80`; returns the family's summary (its size, the pooled seed-level sd, the MDD at the spec's
    seed count)."""
    m = len(comparisons)
    summary: dict[str, Any] = {
        "headline": HEADLINE,
        "alpha": alpha,
        "comparisons": m,
        "spec_seeds": spec_seeds,
        "note": STATISTICS_NOTE,
    }
    for key in ("average", "contact_sensitive_average") if contact else ("average",):
        entries = {n: c.get(key) for n, c in comparisons.items()}
        pvalues = {n: (e["seed_t"]["p"] if e and e.get("seed_t") else None) for n, e in entries.items()}
        tests = holm(pvalues, alpha=alpha, m=m) if m else {}
        variances = []
        for name, e in entries.items():
            if e is None:
                continue
            e["holm"] = tests[name]
            if e.get("seed_t") is None:
                e["headline"] = None
                e["marked"] = False
                e["mdd80"] = None
                continue
            per_seed = list(e["per_seed"].values())
            h = seed_t_interval(per_seed, level=tests[name]["level"])
            lo, hi = h["ci"]
            e["headline"] = {"kind": HEADLINE, "ci": h["ci"], "level": h["level"], "df": h["df"]}
            e["marked"] = bool(tests[name]["rejected"] and (lo > 0 or hi < 0))
            e["mdd80"] = min_detectable_difference(e["seed_t"]["sd"], len(per_seed), alpha=alpha / m)
            variances.append(e["seed_t"]["sd"] ** 2)
        pooled = math.sqrt(float(np.mean(variances))) if variances else None
        summary[key] = {
            "marked": sorted(n for n, e in entries.items() if e and e.get("marked")),
            "pooled_seed_sd": pooled,
            "mdd80": min_detectable_difference(pooled, spec_seeds, alpha=alpha / m)
            if pooled is not None and spec_seeds > 1 and m
            else None,
            "mdd80_last_step": min_detectable_difference(pooled, spec_seeds, alpha=alpha)
            if pooled is not None and spec_seeds > 1
            else None,
        }
    return summary


def _targets(spec, success, tasks, contact_tasks, resamples: int) -> list[dict]:
    """Each spec target: its comparisons (one family for all targets, Holm-corrected together) and whether
    it is met: some (every, with `every`) named arm minus `minus` is resolved (marked) and >= at_least."""
    if not spec.targets:
        return []
    pairs = {f"{a} - {t.minus}": (a, t.minus) for t in spec.targets for a in t.arms}
    comparisons = {
        label: _paired(success, a, b, spec.seeds, tasks, contact_tasks, resamples)
        for label, (a, b) in pairs.items()
    }
    _correct(comparisons, len(spec.seeds), bool(contact_tasks))
    out = []
    for t in spec.targets:
        rows = []
        for a in t.arms:
            label = f"{a} - {t.minus}"
            e = comparisons[label].get(t.on)
            ok = bool(e and e.get("marked") and e["diff"] >= t.at_least)
            rows.append({"comparison": label, "seeds": comparisons[label]["seeds"], **(e or {}), "met": ok})
        met = all(r["met"] for r in rows) if t.every else any(r["met"] for r in rows)
        # not met yet but still open: a comparison short of the spec's seeds (a grid still running, or run
        # with --seeds) may decide it; "not met" is said only with every seed of the spec in
        open_ = [r["comparison"] for r in rows if r["seeds"] < len(spec.seeds)]
        status = "met" if met else ("pending" if open_ else "not met")
        out.append(
            {
                "name": t.name,
                "description": t.description,
                "on": t.on,
                "at_least": t.at_least,
                "every": t.every,
                "met": met,
                "status": status,
                "pending": open_,
                "spec_seeds": len(spec.seeds),
                "comparisons": rows,
                "family": len(pairs),
            }
        )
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
    stats_ = result.get("statistics") or {}
    m = stats_.get("comparisons", "-")
    lines += [
        "",
        "## Table 2 layout (difference from the reference: seed-level t interval, Holm-corrected over the "
        f"{m} comparisons; ** marks a difference that interval excludes)",
        "",
        "| arm | encoder | readout | stage I | training | paired seeds | average | diff [Holm t] "
        "| layout-crossed bootstrap 95% | contact avg | diff [Holm t] | layout-crossed bootstrap 95% |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for n in names:
        a = arms[n]
        cols = []
        for key in ("average", "contact_sensitive_average"):
            d = (a.get("vs_reference") or {}).get(key)
            if d is None:
                cols += ["-", "-"]
            else:
                mark = "**" if d.get("marked") else ""
                cols += [f"{mark}{format_diff(d)}{mark}", _ci(d["layout_crossed_bootstrap"]["ci"])]
        lines.append(
            f"| {n} | {a['encoder']} | {a['readout']} | {a['stage1']} | {a['training']} | "
            f"{(a.get('vs_reference') or {}).get('seeds', '-')} | {_fmt(a['average'])} | "
            f"{cols[0]} | {cols[1]} | {_fmt(a['contact_sensitive_average'])} | {cols[2]} | {cols[3]} |"
        )
    lines += seed_level_table(result)
    lines += targets_table(result)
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


def format_diff(d: dict, interval: str = "headline") -> str:
    """A `vs_reference` entry as the tables print it: "+0.05 [-0.01, +0.11]", with its headline interval (the
    Holm-corrected seed-level t; "[n/a: 1 seed]" with one paired seed) or another of its intervals
    (`interval` = "seed_t", "hierarchical_bootstrap", "layout_crossed_bootstrap")."""
    ci = d.get(interval)
    return f"{_signed(d['diff'])} " + ("[n/a: 1 seed]" if ci is None else _ci(ci["ci"]))


def _ci(ci: Sequence[float]) -> str:
    return f"[{_signed(ci[0])}, {_signed(ci[1])}]"


def seed_level_table(result: dict) -> list[str]:
    """Markdown rows: each comparison's seed-level statistics on the average (the uncorrected t interval,
    Holm's rank, level and adjusted p, the hierarchical bootstrap, the MDD), and the spec's MDD."""
    stats_ = result.get("statistics") or {}
    rows = [(n, (a.get("vs_reference") or {}).get("average")) for n, a in result["arms"].items()]
    rows = [(n, d) for n, d in rows if d]
    if not rows:
        return []
    lines = [
        "",
        "## Seed-level statistics (average; the unit is the training seed)",
        "",
        "| arm | paired seeds | diff | t 95% (uncorrected) | p | Holm rank / level | Holm p | Holm t interval "
        "| hierarchical bootstrap 95% | MDD at 80% power |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for n, d in rows:
        t, h = d.get("seed_t"), d.get("holm") or {}
        lines.append(
            f"| {n} | {len(d['per_seed'])} | {_signed(d['diff'])} | {_ci(t['ci']) if t else '-'} | "
            f"{_p(t['p']) if t else '-'} | "
            + (f"{h['rank']} / {h['level']:.4f}" if h.get("rank") else "-")
            + f" | {_p(h.get('p_adjusted'))} | {_ci(d['headline']['ci']) if d.get('headline') else '-'} | "
            f"{_ci(d['hierarchical_bootstrap']['ci'])} | {_fmt(d.get('mdd80'))} |"
        )
    avg = stats_.get("average") or {}
    if avg.get("mdd80") is not None:
        lines += [
            "",
            f"With the spec's {stats_['spec_seeds']} seeds and the observed seed-level sd of the paired "
            f"differences (pooled over the comparisons: {avg['pooled_seed_sd']:.3f}), the smallest difference "
            f"found with 80% power is {avg['mdd80']:.2f} at alpha / m = {stats_['alpha']} / "
            f"{stats_['comparisons']} (Holm's first step), {avg['mdd80_last_step']:.2f} at alpha = "
            f"{stats_['alpha']} (its last).",
        ]
    return lines


def targets_table(result: dict) -> list[str]:
    """Markdown rows: each spec target, its comparisons and whether it is met."""
    targets = result.get("targets") or []
    if not targets:
        return []
    lines = [
        "",
        f"## Targets (Holm over the {targets[0]['family']} target comparisons)",
        "",
        "| target | comparison | on | at least | paired seeds | diff [Holm t] | resolved | met |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for t in targets:
        for r in t["comparisons"]:
            diff = format_diff(r) if "diff" in r else "-"
            lines.append(
                f"| {t['name']} | {r['comparison']} | {t['on']} | {t['at_least']:+.2f} | {r['seeds']} | {diff} | "
                f"{'yes' if r.get('marked') else 'no'} | {'yes' if r['met'] else 'no'} |"
            )
    lines.append("")
    for t in targets:
        need = "every" if t["every"] else "at least one"
        status = {"met": "MET", "not met": "NOT MET"}.get(t["status"], "NOT YET DECIDED")
        wait = (
            f"; waiting for the spec's {t['spec_seeds']} paired seeds of "
            + ", ".join(
                f"{r['comparison']} (has {r['seeds']})"
                for r in t["comparisons"]
                if r["comparison"] in t["pending"]
            )
            if t["status"] == "pending"
            else ""
        )
        lines.append(
            f"- **{t['name']}: {status}** ({need} comparison resolved and >= {t['at_least']:+.2f}{wait})"
            f"{': ' + t['description'] if t['description'] else ''}"
        )
    return lines


def _p(p: float | None) -> str:
    return "-" if p is None else (f"{p:.3f}" if p >= 0.001 else f"{p:.1e}")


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
            color = "tab:red" if d[key].get("marked") else "tab:gray"
            lo, hi = d[key]["layout_crossed_bootstrap"]["ci"]  # thin, below: the layout-crossed bootstrap
            ax.plot([lo, hi], [i - 0.15, i - 0.15], color=color, lw=1, alpha=0.6)
            if d[key].get("headline"):
                lo, hi = d[key]["headline"]["ci"]
                ax.plot([lo, hi], [i, i], color=color, lw=2.5)
            ax.plot(d[key]["diff"], i, "o", color=color)
        ax.axvline(0, color="k", lw=0.8)
        ax.set_title(f"{title}: difference from {result['reference']}")
        ax.set_xlabel("difference: seed-level t, Holm-corrected (thick); layout-crossed bootstrap 95% (thin)")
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
