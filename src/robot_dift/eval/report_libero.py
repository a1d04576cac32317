"""LIBERO-10 results in the layout of the paper's Table 3a (transfer to language-conditioned control).

Table 3a lists, per method, the average LIBERO-10 success (50 rollouts on each of the 10 tasks,
from LIBERO's fixed initial states) and the trajectory inference time (one 16-step trajectory of
which 8 actions are executed). `robot-dift eval --suite libero-10` writes this table into its
results.md with the evaluated policy's row beside the rows the paper reports, then the per-task
table and the run's facts. The latency column of the evaluated row comes from
`robot-dift bench latency` (the eval loop times whole episodes, simulator included), so it is
left blank here.
"""

from __future__ import annotations

from collections.abc import Sequence

from robot_dift.eval.report import format_per_task, results_markdown
from robot_dift.sim.suites import LIBERO10_TASKS

LIBERO_INIT_STATES = 50  # fixed evaluation initial states LIBERO provides per LIBERO-10 task

# (family, method, success, latency in s) as printed in the paper's Table 3a; reference rows only
PAPER_TABLE3A: tuple[tuple[str, str, float, float], ...] = (
    ("Act.-only", "DP-C", 0.53, 0.50),
    ("Act.-only", "DP-T", 0.58, 0.36),
    ("VLA", "OpenVLA", 0.54, 1.52),
    ("VLA", "pi0", 0.85, 0.09),
    ("VLA", "pi0-FAST", 0.60, 0.09),
    ("Vid.-act.", "UniPi", 0.00, 24.07),
    ("Vid.-act.", "UVA", 0.90, 0.23),
    ("OpenVLA+rep.", "DIFT-VLA", 0.68, 1.75),
    ("DP+rep.", "Robot-DIFT", 0.93, 0.01),
)


def is_libero10(tasks: Sequence[str]) -> bool:
    """True when every evaluated task is a LIBERO-10 task (the Table 3a layout applies)."""
    return bool(tasks) and all(t in LIBERO10_TASKS for t in tasks)


def check_libero_episodes(tasks: Sequence[str], episodes: int) -> None:
    """LIBERO evaluates on its fixed initial states: at most 50 episodes per task."""
    if any(t.startswith("libero_") for t in tasks) and episodes > LIBERO_INIT_STATES:
        raise ValueError(
            f"--episodes {episodes}: LIBERO provides {LIBERO_INIT_STATES} fixed initial states per task, "
            f"so at most {LIBERO_INIT_STATES} evaluation episodes (the protocol uses all {LIBERO_INIT_STATES})"
        )


def format_table3a(result: dict, name: str, latency_s: float | None = None) -> str:
    """Markdown in the layout of Table 3a: the paper's rows, then this run's (success = the mean
    of the per-task success rates; with all 10 tasks x 50 episodes, the paper's average)."""
    lines = ["| Family | Method | Success | Latency (s) | source |", "|---|---|---:|---:|---|"]
    for family, method, success, latency in PAPER_TABLE3A:
        lines.append(f"| {family} | {method} | {success:.2f} | {latency:.2f} | paper |")
    success = "-" if result["average"] is None else f"{result['average']:.2f}"
    latency = "-" if latency_s is None else f"{latency_s:.3f}"
    tasks, episodes = len(result["tasks"]), result["episodes_found"]
    lines.append(
        f"| this run | **{name}** | **{success}** | {latency} | {tasks} tasks, {episodes} episodes |"
    )
    return "\n".join(lines)


def libero_results_markdown(result: dict, name: str) -> str:
    """results.md for a LIBERO-10 evaluation: Table 3a layout, per-task success, the run's facts."""
    head = f"# Closed-loop evaluation on LIBERO-10: {name}\n"
    if not result["complete"]:
        head += f"\n**Incomplete**: {result['episodes_found']} of {result['episodes_expected']} episodes.\n"
    if (
        len(result["tasks"]) < len(LIBERO10_TASKS)
        or result["episodes_expected"] < len(LIBERO10_TASKS) * LIBERO_INIT_STATES
    ):
        head += (
            f"\nA subset ({len(result['tasks'])} tasks, {result['episodes_expected']} episodes): the paper's "
            f"protocol is all 10 tasks x {LIBERO_INIT_STATES} initial states.\n"
        )
    parts = [
        head,
        "## Success (layout of the paper's Table 3a; latency: `robot-dift bench latency`)\n",
        format_table3a(result, name),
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


def results_markdown_for(result: dict, name: str) -> str:
    """The results.md layout that fits the evaluated tasks: Table 3a for LIBERO-10, else Table 1."""
    if is_libero10(list(result["tasks"])):
        return libero_results_markdown(result, name)
    return results_markdown(result, name)
