"""The held-out points of a stand-in's run so far, from its metrics.jsonl files (the run's own report and
held_out_curve.png are written only when it finishes): one JSON per run, written atomically, with a note of
how far the run had got, and a PNG of the curves beside it. Usage:
python extract_curves.py RUN_DIR_OR_PARTIAL OUT.json"""

import json
import os
import sys
import time
from pathlib import Path


def held_out_points(metrics: Path) -> list[dict]:
    points, seen = [], set()
    for line in metrics.read_text().splitlines():
        row = json.loads(line)
        held = {k.removeprefix("held_out/"): v for k, v in row.items() if k.startswith("held_out/")}
        if held and row["step"] not in seen:  # a resumed phase re-measures its first point: keep one
            seen.add(row["step"])
            points.append({"step": row["step"], **held})
    return points


def main(run: str, out: str) -> None:
    run_dir = Path(run)
    phases = {}
    for metrics in sorted(run_dir.glob("*/metrics.jsonl")):
        rows = metrics.read_text().splitlines()
        phases[metrics.parent.name] = {
            "last_step": json.loads(rows[-1])["step"] if rows else 0,
            "held_out": held_out_points(metrics),
        }
    doc = {
        "run": str(run_dir),
        "extracted_utc": time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime()),
        "phases": phases,
    }
    tmp = Path(out).with_suffix(".tmp")
    tmp.write_text(json.dumps(doc, indent=1))
    os.replace(tmp, out)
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
    tmp = png.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=110)
    os.replace(tmp, png)


if __name__ == "__main__":
    main(*sys.argv[1:])
