"""`robot-dift diagnose KIND|all|correlate`: correspondence diagnostics with simulator ground truth.

    robot-dift diagnose correspondence --encoders encoder:dift,backbone:runs/s1/backbone_ema --out runs/diag
    robot-dift diagnose all --encoders robot-dift=backbone:runs/s1/backbone_ema,policy:runs/q/policy --out runs/diag
    robot-dift diagnose correlate --grid runs/grid/reports/cpu-table1 --diagnostics runs/diag --map "Robot-DIFT=robot-dift" ...

Each kind writes DIR/KIND.json ({"kind", "config", "encoders": {name: {metric: value, "maps":
{map: {metric: value}}}}, ...}) and DIR/KIND.png; `all` runs every kind and writes DIR/summary.md.
Encoders (comma-separated, each `[LABEL=]SPEC`): `pixels` and `random[:SEED]` (the reference rows:
raw pixels and a frozen random network; always added when absent), `encoder:NAME[@SOURCE][#K=V]` (a
registry encoder at the tiny preset; SOURCE: a teacher/SD folder or an export; K=V: config fields), `backbone:EXPORT`
(any encoder export, with its S2-FPN when it carries one) and `policy:PATH` (a saved policy).
Every frame, point set and encoder-noise draw follows from the options (layouts:
--split/--episodes/--layout-seed; points and raw DIFT's noise: --seed, --encoder-noise), all
recorded in the JSON's "config". Progress goes to stderr.
`correlate` reads a comparison grid's results.json and a diagnostics folder and writes the
Spearman correlation of every metric with closed-loop success across arms (correlate.py).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from robot_dift.diagnose import KINDS
from robot_dift.io_utils import write_json_atomic, write_text_atomic


def _csv(text: str) -> tuple[str, ...]:
    return tuple(t.strip() for t in text.split(",") if t.strip())


def _floats(text: str) -> tuple[float, ...]:
    return tuple(float(t) for t in _csv(text))


def _ints(text: str) -> tuple[int, ...]:
    return tuple(int(t) for t in _csv(text))


def _kind_options(d) -> argparse.ArgumentParser:
    from robot_dift.diagnose.features import NOISE_MODES, SPEC_GRAMMAR

    p = argparse.ArgumentParser(add_help=False)
    p.add_argument(
        "--encoders",
        type=_csv,
        default=("pixels", "random"),
        help=f"comma-separated feature sources, each {SPEC_GRAMMAR}; pixels and random are always "
        "added as reference rows (default: pixels,random)",
    )
    p.add_argument(
        "--tasks",
        type=_csv,
        default=d.tasks,
        help=f"comma-separated MetaWorld tasks (default: {','.join(d.tasks)})",
    )
    p.add_argument(
        "--out", required=True, type=Path, help="output folder for KIND.json / KIND.png (/ summary.md)"
    )
    p.add_argument(
        "--threads", type=int, default=1, help="torch CPU threads (default 1: fastest on a shared CPU)"
    )
    p.add_argument(
        "--size", type=int, default=d.size, help=f"square render side in pixels (default {d.size})"
    )
    p.add_argument("--camera", default=d.camera, help=f"camera every kind renders (default {d.camera})")
    p.add_argument(
        "--episodes",
        type=_ints,
        default=d.episodes,
        help="comma-separated layout indices; sensitivity's two scenes are the first two (default 0,1,2)",
    )
    p.add_argument("--split", default=d.split, choices=("train", "eval"), help="which layouts (default eval)")
    p.add_argument(
        "--layout-seed",
        type=int,
        default=d.layout_seed,
        help="base seed hashed into layout seeds (default 0)",
    )
    p.add_argument(
        "--seed",
        type=int,
        default=d.seed,
        help="surface-point sampling, probe draws and stochastic encoders' noise (default 0)",
    )
    p.add_argument(
        "--encoder-noise",
        default=d.encoder_noise,
        choices=NOISE_MODES,
        help="raw DIFT's noise: per-image (each frame of a call its own keyed draw; deployment) or "
        "shared (one draw for every frame; isolates the scene change) (default per-image)",
    )
    p.add_argument(
        "--points",
        type=int,
        default=d.points,
        help=f"correspondence points per frame pair (default {d.points})",
    )
    p.add_argument(
        "--sensitivity-points",
        type=int,
        default=d.sensitivity_points,
        help="points per sensitivity matrix (default 5)",
    )
    p.add_argument(
        "--pairs", type=_csv, default=d.pairs, help="correspondence pairs: moved,camera,time (default all)"
    )
    p.add_argument(
        "--pair-camera",
        default=d.pair_camera,
        help=f"second camera of the 'camera' pair (default {d.pair_camera})",
    )
    p.add_argument(
        "--move-mm",
        type=_floats,
        default=d.move_mm,
        help="'moved' pair: x,y,z translation in mm (default 30,20,0)",
    )
    p.add_argument(
        "--move-deg", type=float, default=d.move_deg, help="'moved' pair: turn about world z (default 15)"
    )
    p.add_argument(
        "--demo-steps",
        type=int,
        default=d.demo_steps,
        help="'time' pairs: expert rollout length (default 120)",
    )
    p.add_argument("--time-stride", type=int, default=d.time_stride, help="'time' pairs: frame gap in steps")
    p.add_argument(
        "--grid", type=int, default=d.grid, help="common grid for CKA / energy cosine (default 16)"
    )
    p.add_argument(
        "--perturb-mm",
        type=_floats,
        default=d.perturb_mm,
        help="translations per axis, mm (default 1,2,5,10)",
    )
    p.add_argument(
        "--perturb-deg",
        type=_floats,
        default=d.perturb_deg,
        help="rotations per axis, degrees (default 1,2,5)",
    )
    p.add_argument(
        "--probe-samples",
        type=int,
        default=d.probe_samples,
        help="ridge-probe frames (75%% train) (default 48)",
    )
    p.add_argument(
        "--wrong-task", default=None, help="caption: whose instruction is the wrong one (default: next task)"
    )
    return p


def register_cli(subparsers: argparse._SubParsersAction) -> None:
    from robot_dift.diagnose.config import DiagnoseConfig

    p = subparsers.add_parser(
        "diagnose",
        help="correspondence diagnostics with simulator ground truth",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    kinds = p.add_subparsers(dest="kind", required=True, metavar="KIND|all|correlate")
    common = _kind_options(DiagnoseConfig())
    for kind in (*KINDS, "all"):
        k = kinds.add_parser(
            kind,
            parents=[common],
            help="every kind, and DIR/summary.md" if kind == "all" else f"the {kind} diagnostic",
        )
        k.set_defaults(func=main)
    c = kinds.add_parser(
        "correlate",
        help="Spearman rank correlation of each diagnostic metric with closed-loop success across arms",
        description=(
            "Reads GRID/results.json (cells: arm, task, seed, successes, episodes, ...) and the "
            "KIND.json files of DIAGNOSTICS; per kind, each arm's success is pooled over the cells on "
            "the kind's tasks; writes OUT (default DIAGNOSTICS/correlation.json) and its .md beside it."
        ),
    )
    c.add_argument(
        "--grid",
        required=True,
        type=Path,
        help="a grid report folder (<root>/reports/<spec>), a grid root with one spec, or a results.json",
    )
    c.add_argument("--diagnostics", required=True, type=Path, help="folder of KIND.json files")
    c.add_argument(
        "--map",
        action="append",
        default=[],
        metavar="ARM=SOURCE",
        help="a grid arm and the diagnostics encoder name that stands for it (repeat per arm; an arm "
        "given several sources gets their mean)",
    )
    c.add_argument(
        "--tasks",
        default="same",
        choices=("same", "all"),
        help="success over the grid cells on the diagnostics' tasks (same, default) or every cell (all)",
    )
    c.add_argument(
        "--out", type=Path, default=None, help="report JSON (default DIAGNOSTICS/correlation.json)"
    )
    c.set_defaults(func=correlate_main)


def correlate_main(args: argparse.Namespace) -> int:
    from robot_dift.diagnose.config import json_ready
    from robot_dift.diagnose.correlate import correlate_grid, correlation_markdown, parse_mapping

    report = correlate_grid(args.grid, args.diagnostics, parse_mapping(args.map), args.tasks)
    out = args.out or args.diagnostics / "correlation.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out, json_ready(report))
    text = correlation_markdown(report)
    write_text_atomic(out.with_suffix(".md"), text, fsync=False)
    print(text)
    print(f"wrote {out} and {out.with_suffix('.md')}")
    return 0


def _config(args: argparse.Namespace):
    from robot_dift.diagnose.config import DiagnoseConfig

    return DiagnoseConfig(
        tasks=args.tasks,
        camera=args.camera,
        size=args.size,
        episodes=args.episodes,
        split=args.split,
        layout_seed=args.layout_seed,
        seed=args.seed,
        encoder_noise=args.encoder_noise,
        points=args.points,
        sensitivity_points=args.sensitivity_points,
        pairs=args.pairs,
        pair_camera=args.pair_camera,
        move_mm=args.move_mm,
        move_deg=args.move_deg,
        demo_steps=args.demo_steps,
        time_stride=args.time_stride,
        grid=args.grid,
        perturb_mm=args.perturb_mm,
        perturb_deg=args.perturb_deg,
        probe_samples=args.probe_samples,
        wrong_task=args.wrong_task,
        extra={"encoders": list(args.encoders), "threads": args.threads},
    )


def run_kinds(kinds, sources, config, out: Path) -> dict[str, dict]:
    """Run kinds, writing OUT/KIND.json (atomically) and OUT/KIND.png; returns the in-memory results."""
    from robot_dift.diagnose import kind_functions
    from robot_dift.diagnose.config import json_ready, log

    out.mkdir(parents=True, exist_ok=True)
    results = {}
    for kind in kinds:
        run, plot, _ = kind_functions(kind)
        log(kind, f"start: encoders {', '.join(s.name for s in sources)}; tasks {', '.join(config.tasks)}")
        result = run(sources, config)
        write_json_atomic(out / f"{kind}.json", json_ready(result))
        plot(result, out / f"{kind}.png")
        log(kind, f"wrote {out / f'{kind}.json'} and {kind}.png")
        results[kind] = result
    return results


def _fmt(value) -> str:
    if isinstance(value, float):
        return f"{value:.3f}"
    return "–" if value is None else str(value)


def summary_markdown(results: dict[str, dict]) -> str:
    """One table per kind: encoders in rows, the kind's headline metrics (primary map) in columns."""
    from robot_dift.diagnose import kind_functions

    lines = ["# Diagnostics summary", ""]
    first = next(iter(results.values()))
    cfg = first["config"]
    lines += [
        f"Tasks {', '.join(cfg['tasks'])}; camera {cfg['camera']} at {cfg['size']} px; layouts {cfg['split']} "
        f"episodes {list(cfg['episodes'])} (base seed {cfg['layout_seed']}); point seed {cfg['seed']}.",
        "Metrics are each encoder's primary map (the fused S2-FPN map when it has one). Full tables: KIND.json.",
        "",
    ]
    for kind, result in results.items():
        _, _, headline = kind_functions(kind)
        lines += [
            f"## {kind}",
            "",
            "| encoder | map | " + " | ".join(headline) + " |",
            "|---|---|" + "---|" * len(headline),
        ]
        for name, entry in result["encoders"].items():
            lines.append(
                f"| {name} | {entry['primary_map']} | "
                + " | ".join(_fmt(entry.get(k)) for k in headline)
                + " |"
            )
        for key, pair in result.get("pairs", {}).items():
            metric = "cka" if kind == "cka" else "energy_cosine"
            lines.append(
                f"| {key.replace('|', ' vs ')} | primary vs primary | {metric} {_fmt(pair.get(metric))} |"
                + " |" * (len(headline) - 1)
            )
        notes = [n for e in result["encoders"].values() for n in e.get("notes", [])] + result.get("notes", [])
        if kind == "perturbation":
            for task, gt in result["ground_truth"].items():
                px = gt["px_per_mm"]
                scale = ", ".join(f"{m:g} mm = {m * px:.2f} px" for m in cfg["perturb_mm"])
                notes.append(
                    f"{task}: {px:.3f} px per mm of translation at this camera and size ({scale}; "
                    f"report px beside mm: below 1 px a small change is no feature failure)"
                )
        if kind == "correspondence":
            for task, gt in result["ground_truth"].items():
                for p in gt["pairs"]:
                    ident = (
                        f", no-motion guess pck@2 {_fmt(p.get('identity_pck@2'))}"
                        if "identity_pck@2" in p
                        else ""
                    )
                    notes.append(
                        f"{task} {p['pair']}: {p['n_visible_both']}/{p['n_points']} points visible in both, "
                        f"median motion {_fmt(p['motion_px'])} px{ident}"
                    )
        lines += [""] + [f"- {n}" for n in notes] + [""]
    return "\n".join(lines)


REFERENCES = ("pixels", "random")


def with_references(specs) -> list[str]:
    """The encoder specs with the reference rows (raw pixels, a frozen random net) first, added if absent."""
    from robot_dift.diagnose.features import split_label

    specs = list(dict.fromkeys(specs))
    present = {split_label(s)[1].partition(":")[0] for s in specs}
    return [r for r in REFERENCES if r not in present] + specs


def main(args: argparse.Namespace) -> int:
    import torch

    from robot_dift.diagnose.features import load_sources
    from robot_dift.diagnose.spatial import clear_cache

    if args.threads < 1:
        raise ValueError(f"--threads {args.threads} must be >= 1")
    torch.set_num_threads(args.threads)
    args.encoders = with_references(args.encoders)
    config = _config(args)
    sources = load_sources(args.encoders)
    kinds = list(KINDS) if args.kind == "all" else [args.kind]
    results = run_kinds(kinds, sources, config, args.out)
    clear_cache()
    if args.kind == "all":
        write_text_atomic(args.out / "summary.md", summary_markdown(results), fsync=False)
        print(f"wrote {args.out / 'summary.md'}")
    for kind in kinds:
        print(f"wrote {args.out / f'{kind}.json'} and {args.out / f'{kind}.png'}")
    return 0
