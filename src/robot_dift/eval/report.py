"""Evaluation records -> per-task / per-category results, as JSON and as the paper's tables.

Aggregation follows the paper: a task's score is its success rate over its rollouts; a
category's score is the mean of its tasks' rates (Table 1: "category means over 50 rollouts per
task"); the Average and the contact-sensitive average (buttons + insertion) are task-weighted
means over the tasks they cover (the appendix's per-task table shows that both are).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

from robot_dift.sim.suites import CATEGORIES, CONTACT_SENSITIVE_CATEGORIES, OTHER_CATEGORY, task_category


def _mean(values: Sequence[float]) -> float | None:
    return sum(values) / len(values) if values else None


def summarize(records: Iterable[dict], tasks: Sequence[str], episodes: int) -> dict:
    """Aggregate episode records of `tasks` x range(`episodes`) (other records are ignored).

    Returns {"tasks": {task: {...}}, "categories": {cat: rate}, "average", "contact_sensitive_average",
    "episodes_expected", "episodes_found", "complete"}.
    """
    wanted = {(t, e) for t in tasks for e in range(episodes)}
    by_task: dict[str, list[dict]] = {t: [] for t in tasks}
    for rec in records:
        if (rec["task"], rec["episode"]) in wanted:
            by_task[rec["task"]].append(rec)
    per_task = {}
    for task in tasks:
        recs = sorted(by_task[task], key=lambda r: r["episode"])
        successes = [r for r in recs if r["success"]]
        per_task[task] = {
            "category": task_category(task),
            "episodes": len(recs),
            "successes": len(successes),
            "success_rate": len(successes) / len(recs) if recs else None,
            "mean_steps_to_success": _mean([r["first_success_step"] for r in successes]),
            "mean_episode_seconds": _mean([r["seconds"] for r in recs]),
        }
    rated = {t: s["success_rate"] for t, s in per_task.items() if s["success_rate"] is not None}
    order = [c for c in (*CATEGORIES, OTHER_CATEGORY) if any(s["category"] == c for s in per_task.values())]
    order += sorted({s["category"] for s in per_task.values()} - set(order))
    categories = {c: _mean([r for t, r in rated.items() if per_task[t]["category"] == c]) for c in order}
    contact = [r for t, r in rated.items() if per_task[t]["category"] in CONTACT_SENSITIVE_CATEGORIES]
    found = sum(s["episodes"] for s in per_task.values())
    return {
        "tasks": per_task,
        "categories": categories,
        "average": _mean(list(rated.values())),
        "contact_sensitive_average": _mean(contact),
        "episodes_expected": len(wanted),
        "episodes_found": found,
        "complete": found == len(wanted),
    }


def _fmt(x: float | None) -> str:
    return "-" if x is None else f"{x:.2f}"


def _category_title(cat: str) -> str:
    return cat[0].upper() + cat[1:]


def format_table1(results: Sequence[dict], names: Sequence[str]) -> str:
    """Markdown in the layout of the paper's Table 1: categories as rows, one column per policy,
    then the Average and the contact-sensitive average. `results` are `summarize` outputs."""
    if len(results) != len(names):
        raise ValueError(f"{len(results)} results but {len(names)} names")
    cats = list(dict.fromkeys(c for r in results for c in r["categories"]))
    lines = ["| Category | " + " | ".join(names) + " |", "|---|" + "---:|" * len(names)]
    for cat in cats:
        lines.append(
            f"| {_category_title(cat)} | "
            + " | ".join(_fmt(r["categories"].get(cat)) for r in results)
            + " |"
        )
    lines.append("| **Average** | " + " | ".join(_fmt(r["average"]) for r in results) + " |")
    if any(r["contact_sensitive_average"] is not None for r in results):
        lines.append(
            "| **Contact-sensitive average** | "
            + " | ".join(_fmt(r["contact_sensitive_average"]) for r in results)
            + " |"
        )
    return "\n".join(lines)


def format_per_task(results: Sequence[dict], names: Sequence[str]) -> str:
    """Markdown in the layout of the appendix's per-task table (category, task, one column each)."""
    tasks = list(dict.fromkeys(t for r in results for t in r["tasks"]))
    cat_order = list(dict.fromkeys(c for r in results for c in r["categories"]))

    def category(task: str) -> str:
        return next(r["tasks"][task]["category"] for r in results if task in r["tasks"])

    tasks.sort(key=lambda t: cat_order.index(category(t)) if category(t) in cat_order else len(cat_order))
    lines = [
        "| Category | Task | " + " | ".join(names) + " | episodes |",
        "|---|---|" + "---:|" * (len(names) + 1),
    ]
    last_cat = None
    for task in tasks:
        cat = category(task)
        rates = [_fmt(r["tasks"][task]["success_rate"]) if task in r["tasks"] else "-" for r in results]
        eps = "/".join(str(r["tasks"][task]["episodes"]) for r in results if task in r["tasks"])
        lines.append(
            f"| {_category_title(cat) if cat != last_cat else ''} | {task} | "
            + " | ".join(rates)
            + f" | {eps} |"
        )
        last_cat = cat
    return "\n".join(lines)


def results_markdown(result: dict, name: str) -> str:
    """The full `results.md`: Table 1 layout, then the per-task table, then the run's facts."""
    head = f"# Closed-loop evaluation: {name}\n"
    if not result["complete"]:
        head += f"\n**Incomplete**: {result['episodes_found']} of {result['episodes_expected']} episodes.\n"
    parts = [
        head,
        "## Success by category (layout of the paper's Table 1)\n",
        format_table1([result], [name]),
        "\n## Success by task\n",
        format_per_task([result], [name]),
    ]
    run = result.get("run")
    if run:
        parts.append(
            "\n## Run\n\n"
            + "\n".join(f"- {k}: {v}" for k, v in run.items() if not isinstance(v, (dict, list)))
        )
    return "\n".join(parts) + "\n"
