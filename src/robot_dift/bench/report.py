"""`robot-dift bench report`: success, per-chunk latency, peak memory and episodes/min, one row per policy.

    robot-dift bench report --out runs/report \\
        --success robot-dift=runs/eval/robot_dift  --success runs/grid/reports/cpu-table1 \\
        --latency robot-dift=docs/measured/latency_paper_cpu.json:policy_chunk \\
        --speed robot-dift=runs/bench/eval_speed.json:policy

Each source is named by the policy it belongs to (NAME=...), so the table joins them explicitly:

    --success NAME=PATH        an eval folder (or its results.json): its average and contact-sensitive
                               average success; `--success PATH` with no NAME reads a comparison grid's
                               results.json and adds one policy per arm
    --latency NAME=FILE:ROW[@DTYPE]   a `bench latency` JSON's row (e.g. policy_chunk,
                               policy_chunk_onnx): median ms per chunk, process CPU ms, peak memory;
                               the most views measured, and the fastest precision unless @DTYPE
    --speed NAME=FILE[:KEY[:ROW]]     a `bench eval` JSON: episodes/min of policy KEY (default
                               "policy"), row ROW (default: the fastest row, e.g. batch=8)

Writes OUT/report.json, OUT/report.md (the table) and OUT/report.png (one panel per measure).
Missing measures are left empty, never guessed.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from robot_dift.io_utils import write_json_atomic, write_text_atomic
from robot_dift.records import results_json

COLUMNS = (
    ("success", "success", "{:.2f}"),
    ("contact_success", "contact-sensitive success", "{:.2f}"),
    ("episodes", "episodes", "{:d}"),
    ("chunk_ms", "per-chunk latency ms", "{:.1f}"),
    ("chunk_cpu_ms", "per-chunk CPU ms", "{:.1f}"),
    ("peak_mem_mb", "peak memory MB", "{:.0f}"),
    ("episodes_per_min", "episodes/min", "{:.1f}"),
)


def _named(item: str, flag: str) -> tuple[str | None, str]:
    name, sep, rest = item.partition("=")
    if not sep:
        return None, item
    if not name or not rest:
        raise ValueError(f"{flag} {item!r}: expected NAME=VALUE")
    return name, rest


def read_success(path: str | Path, name: str | None = None) -> dict[str, dict[str, Any]]:
    """{policy: {success, contact_success, episodes, source}} from an eval or grid results.json."""
    file = results_json(path)
    data = json.loads(file.read_text())
    if "arms" in data and "cells" in data:  # a comparison grid: one policy per arm
        arms = data["arms"] if name is None else {name: data["arms"].get(name)}
        if any(v is None for v in arms.values()):
            raise KeyError(f"{file}: no arm {name!r}; it has {', '.join(data['arms'])}")
        out = {}
        for arm, row in arms.items():
            cells = [c for c in data["cells"] if c["arm"] == arm]
            out[arm] = {
                "success": row.get("average"),
                "contact_success": row.get("contact_sensitive_average"),
                "episodes": sum(c["episodes"] for c in cells),
                "success_source": str(file),
            }
        return out
    if "average" not in data:
        raise ValueError(
            f"{file}: neither an eval results.json (average, tasks) nor a grid one (arms, cells)"
        )
    return {
        name or data.get("name") or Path(path).name: {
            "success": data["average"],
            "contact_success": data.get("contact_sensitive_average"),
            "episodes": data.get("episodes_found"),
            "success_source": str(file),
        }
    }


def read_latency(spec: str) -> dict[str, Any]:
    """FILE:ROW[@DTYPE] of a bench latency JSON -> the row's chunk ms, CPU ms, peak memory."""
    file, sep, row = spec.rpartition(":")
    if not sep or not file:
        raise ValueError(f"--latency {spec!r}: expected NAME=FILE:ROW[@DTYPE] (e.g. lat.json:policy_chunk)")
    row, _, dtype = row.partition("@")
    data = json.loads(Path(file).read_text())
    records = [r for r in data["records"] if r["model"] == row and (not dtype or r["dtype"] == dtype)]
    if not records:
        rows = sorted({f"{r['model']}@{r['dtype']}" for r in data["records"]})
        raise KeyError(f"{file}: no row {row!r}{'@' + dtype if dtype else ''}; it has {', '.join(rows)}")
    views = max((r["views"] or 0) for r in records)
    best = min((r for r in records if (r["views"] or 0) == views), key=lambda r: r["median_ms"])
    return {
        "chunk_ms": best["median_ms"],
        "chunk_cpu_ms": best.get("cpu_median_ms"),
        "peak_mem_mb": best.get("peak_mem_mb"),
        "latency_row": f"{row} ({views or '-'} views, {best['dtype']})",
        "latency_load": best.get("loadavg_1min"),
        "latency_source": file,
    }


def read_speed(spec: str) -> dict[str, Any]:
    """FILE[:KEY[:ROW]] of a bench eval JSON -> episodes/min (the fastest row unless ROW)."""
    parts = spec.split(":")
    file, key = parts[0], parts[1] if len(parts) > 1 and parts[1] else "policy"
    data = json.loads(Path(file).read_text())
    rows = data.get("results", {}).get(key)
    if rows is None:
        raise KeyError(f"{file}: no policy {key!r}; it has {', '.join(data.get('results', {}))}")
    label = parts[2] if len(parts) > 2 else max(rows, key=lambda k: rows[k]["episodes_per_minute"])
    if label not in rows:
        raise KeyError(f"{file}: {key} has no row {label!r}; rows: {', '.join(rows)}")
    return {
        "episodes_per_min": rows[label]["episodes_per_minute"],
        "speed_row": label,
        "speed_source": file,
    }


def collect(success: list[str], latency: list[str], speed: list[str]) -> dict[str, dict[str, Any]]:
    policies: dict[str, dict[str, Any]] = {}
    for item in success:
        name, path = _named(item, "--success")
        for policy, row in read_success(path, name).items():
            policies.setdefault(policy, {}).update(row)
    for flag, items, reader in (("--latency", latency, read_latency), ("--speed", speed, read_speed)):
        for item in items:
            name, spec = _named(item, flag)
            if name is None:
                raise ValueError(f"{flag} {item!r}: name the policy it belongs to (NAME=...)")
            policies.setdefault(name, {}).update(reader(spec))
    if not policies:
        raise ValueError("nothing to report: give --success, --latency and/or --speed sources")
    return policies


def markdown(policies: dict[str, dict[str, Any]]) -> str:
    lines = [
        "| policy | " + " | ".join(title for _, title, _ in COLUMNS) + " |",
        "|---|" + "---:|" * len(COLUMNS),
    ]
    for name, row in policies.items():
        cells = [fmt.format(row[k]) if row.get(k) is not None else "-" for k, _, fmt in COLUMNS]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines += ["", "Sources:"]
    for name, row in policies.items():
        where = [
            f"success: {row['success_source']}" if "success_source" in row else None,
            f"latency: {row['latency_row']} in {row['latency_source']} (load {row.get('latency_load')})"
            if "latency_source" in row
            else None,
            f"episodes/min: {row['speed_row']} in {row['speed_source']}" if "speed_source" in row else None,
        ]
        lines.append(f"- {name}: " + "; ".join(w for w in where if w))
    return "\n".join(lines) + "\n"


def plot(policies: dict[str, dict[str, Any]], path: Path) -> None:
    import matplotlib  # lazy: heavy dependency (matplotlib), plotting only

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # lazy: heavy dependency (matplotlib), plotting only

    panels = [("success", "success", (0, 1)), ("chunk_ms", "per-chunk latency (ms)", None)]
    panels += [("peak_mem_mb", "peak memory (MB)", None), ("episodes_per_min", "episodes / min", None)]
    names = list(policies)
    fig, axes = plt.subplots(1, len(panels), figsize=(3.2 * len(panels), 0.5 * len(names) + 1.8))
    for ax, (key, title, lim) in zip(axes, panels, strict=True):
        values = [policies[n].get(key) for n in names]
        ax.barh(range(len(names)), [v or 0.0 for v in values], color="tab:blue")
        for i, v in enumerate(values):
            ax.text(v or 0.0, i, " -" if v is None else f" {v:.3g}", va="center", fontsize=8)
        ax.set_yticks(range(len(names)), names if ax is axes[0] else [""] * len(names))
        ax.invert_yaxis()
        ax.set_title(title, fontsize=9)
        if lim:
            ax.set_xlim(*lim)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_report(out: str | Path, success=(), latency=(), speed=()) -> dict[str, Any]:
    policies = collect(list(success), list(latency), list(speed))
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    report = {"columns": [k for k, _, _ in COLUMNS], "policies": policies}
    write_json_atomic(out / "report.json", report)
    write_text_atomic(out / "report.md", markdown(policies))
    plot(policies, out / "report.png")
    return report


def run(args: argparse.Namespace) -> int:
    write_report(args.out, args.success or (), args.latency or (), args.speed or ())
    print((Path(args.out) / "report.md").read_text())
    return 0


def register_cli(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "report",
        help="success, per-chunk latency, peak memory, episodes/min per policy -> JSON, markdown, PNG",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--out", required=True, help="folder for report.json, report.md, report.png")
    p.add_argument("--success", action="append", help="NAME=EVAL_DIR, or GRID_DIR (every arm); repeatable")
    p.add_argument("--latency", action="append", help="NAME=LATENCY_JSON:ROW[@DTYPE]; repeatable")
    p.add_argument("--speed", action="append", help="NAME=EVAL_SPEED_JSON[:KEY[:ROW]]; repeatable")
    p.set_defaults(func=run)
