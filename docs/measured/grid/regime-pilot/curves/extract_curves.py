"""The held-out points of a stand-in's run so far, from its phases' metrics.jsonl (the run's own report and
held_out_curve.png are written only when it finishes): one JSON per run with how far each phase had got,
and a PNG of the curves beside it. Steps follow `PhaseResult.held_out_curve`: a point at step s is the
weights after s steps. Usage:

    python extract_curves.py RUN_DIR_OR_PARTIAL OUT.json
"""

import sys
import time
from pathlib import Path

from robot_dift.io_utils import atomic_file, write_json_atomic
from robot_dift.teacher.phase import HELD_OUT_PREFIX, read_metrics


def held_out_points(rows: list[dict]) -> list[dict]:
    points = {}  # by step: a resumed phase re-measures its first point, and one is kept
    for row in rows:
        held = {k.removeprefix(HELD_OUT_PREFIX): v for k, v in row.items() if k.startswith(HELD_OUT_PREFIX)}
        if held:  # a row's step counts the step it logs, whose evaluation ran before it
            points.setdefault(int(row["step"]) - 1, {"step": int(row["step"]) - 1, **held})
    return list(points.values())


def main(run: str, out: str) -> None:
    run_dir = Path(run)
    phases = {}
    for phase_dir in sorted(p.parent for p in run_dir.glob("*/metrics.jsonl")):
        rows = read_metrics(phase_dir)
        phases[phase_dir.name] = {
            "last_step": rows[-1]["step"] if rows else 0,
            "held_out": held_out_points(rows),
        }
    doc = {
        "run": str(run_dir),
        "extracted_utc": time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime()),
        "phases": phases,
    }
    write_json_atomic(out, doc, indent=1)
    plot(doc, Path(out).with_suffix(".png"))


def plot(doc: dict, png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    phases = {k: v for k, v in doc["phases"].items() if v["held_out"]}
    fig, axes = plt.subplots(1, len(phases), figsize=(5 * len(phases), 3.6), squeeze=False)
    for ax, (name, phase) in zip(axes[0], phases.items(), strict=True):
        keys = [k for k in phase["held_out"][0] if k != "step" and not k.startswith("ema_")]
        steps = [p["step"] for p in phase["held_out"]]
        for k in keys:
            ax.plot(steps, [p[k] for p in phase["held_out"]], marker=".", label=k)
        ax.set_yscale("log")
        ax.set_xlabel("step")
        ax.set_title(f"{name}: held-out (to step {phase['last_step']})")
        ax.legend(fontsize=7)
    fig.suptitle(f"{Path(doc['run']).name}, extracted {doc['extracted_utc']} UTC", fontsize=9)
    fig.tight_layout()
    with atomic_file(png, keep_suffix=True) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main(*sys.argv[1:])
