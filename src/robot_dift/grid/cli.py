"""`robot-dift grid --spec FILE`: the paper's controlled comparisons as one resumable command.

    robot-dift grid --spec cpu-table1 --dry-run          # the plan and its estimated time
    robot-dift grid --spec cpu-table1 --out runs/grid    # run (re-run the same command to resume)
    robot-dift grid --spec cpu-table1 --out runs/grid --report --latency docs/measured/latency_paper_cpu.json
    robot-dift grid --spec cpu-table1 --out runs/grid --report --report-to docs/measured/my_run  # elsewhere
    robot-dift grid --spec cpu-table2 --out runs/grid --seeds 0   # a first look: one seed of every arm
    robot-dift grid --spec cpu-table1 --spec cpu-table2 --out runs/grid   # both, one runner, lanes shared
    robot-dift grid --spec my_grid.toml --lanes 8        # on a bigger machine
    robot-dift grid --spec cpu-table1 --out runs/grid --archive docs/measured/grid/cells  # commit DIR
    robot-dift grid --spec table1 --out /shared/grid --executor slurm --slurm-partition gpu  # on Slurm
    robot-dift grid --spec table1 --out /shared/grid --executor slurm --detach   # submit the graph, return
    robot-dift grid --spec table1 --out /shared/grid --status      # every job: state, Slurm id, node, log
    robot-dift grid --spec table1 --out /shared/grid --cancel      # cancel its queued and running jobs

`--spec` takes a TOML file or the name of a shipped spec (table1, table2 at paper scale;
cpu-table1, cpu-table2, cpu-pilot at CPU scale; see robot_dift/grid/specs/). Several specs may
share one `--out` root: jobs they have in common (demonstrations, stand-ins, Stage I runs, even
whole arms) are built once. Finished jobs are never recomputed; deleting a cell's folder
(`<out>/eval/<arm>/seed<k>/<task>`) recomputes only that cell. `--seeds` runs a subset of the
spec's training seeds (the plan is seed-major anyway; this lets one spec's first seed land before
another spec's later seeds); the report always covers every seed of the spec found on disk. Each
spec's report (results.json, results.md, forest.png) goes to `<out>/reports/<spec name>/`, which a
running grid rewrites after every cell; `--report --report-to DIR` writes it to `DIR/<spec name>/`
instead, so a snapshot taken while the grid runs is never overwritten under it.
`--archive DIR` keeps the finished cells' episode records in DIR (kilobytes; the root's checkpoints
are not copied) and restores from it the cells a root lacks, so a fresh checkout of a committed DIR
resumes where the last run stopped; the training that only finished cells need is not run again.
Several `--spec` run together on one `--out` (one runner per root): their jobs once each, seed-major
across the specs, so a lane one spec cannot use (its next job waits on another) runs the other's.
`--executor slurm` runs every job as a Slurm job (submitit; the `slurm` extra), with what the spec's
`[resources.<kind>]` ask for and the `--slurm-*` overrides; the root must be on storage every node
shares. Re-running the command resumes there too: a job still queued or running is never submitted
twice, a failed, cancelled or preempted one is submitted again and continues from its checkpoints
(docs/cluster.md).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from collections import Counter
from pathlib import Path

from robot_dift.grid.archive import restorable, restore_cells, save_cells
from robot_dift.grid.executors import EXECUTORS, make_executor
from robot_dift.grid.plan import GridPlan, UnionPlan
from robot_dift.grid.report import read_latency, report_dir, write_report
from robot_dift.grid.resources import RESOURCE_FIELDS
from robot_dift.grid.runner import format_status, root_lock, write_status
from robot_dift.grid.spec import load_spec


def print_plan(plan: GridPlan, lanes: int, assume_done: frozenset[str] = frozenset()) -> None:
    spec = plan.spec
    pending = plan.pending(assume_done)
    kinds = Counter(j.kind for j in plan.jobs.values())
    todo = Counter(j.kind for j in pending)
    print(f"grid {spec.name} -> {plan.root}  ({spec.preset} preset)")
    print(f"  arms ({len(spec.arms)}): {', '.join(a.name for a in spec.arms)}; reference: {spec.reference}")
    print(f"  tasks ({len(spec.target_tasks)}): {', '.join(spec.target_tasks)}")
    print(f"  seeds: {list(spec.seeds)}; {spec.eval.episodes} episodes per (arm, task, seed)")
    if kinds["teacher"]:  # pinned for this CPU, and part of the teacher's name (Standins)
        from robot_dift.precision import cpu_capability  # lazy: torch

        p, cap = plan.teacher_precision(), cpu_capability()["cpu_capability"]
        print(f"  teacher stand-in: VAE {p['vae_precision']}, U-Net {p['unet_precision']} (this CPU: {cap});"
              " cells of a teacher trained in another precision are other jobs")  # fmt: skip
    for kind in ("demos", "teacher", "dino", "latent", "train", "vla", "eval"):
        if kinds[kind]:
            est = sum(j.estimate_s for j in pending if j.kind == kind)
            print(f"  {kind:<8} {kinds[kind]:>4} jobs, {todo[kind]:>4} to run  ~{est / 60:7.1f} lane-min")
    print(f"  total    {_to_run(plan, lanes, assume_done)}")


def _to_run(plan: GridPlan | UnionPlan, lanes: int, assume_done: frozenset[str] = frozenset()) -> str:
    e = plan.estimate(lanes, assume_done)
    return f"{e['jobs']} jobs to run: ~{e['wall_seconds_estimate'] / 3600:.1f} h in {lanes} lane(s)"


def parse_seeds(text: str | None, spec_seeds: tuple[int, ...]) -> tuple[int, ...]:
    """`--seeds 0,2` -> (0, 2), each one of the spec's seeds; None -> all of them."""
    if text is None:
        return spec_seeds
    try:
        seeds = tuple(int(s) for s in text.split(",") if s.strip())
    except ValueError:
        raise ValueError(f"--seeds: {text!r} is not a comma-separated list of integers") from None
    unknown = [s for s in seeds if s not in spec_seeds]
    if not seeds or unknown or len(set(seeds)) != len(seeds):
        raise ValueError(
            f"--seeds: {text!r} must name distinct seeds of the spec, which has {list(spec_seeds)}"
        )
    return seeds


def run(args: argparse.Namespace) -> int:
    specs = [load_spec(name) for name in args.spec]
    names = [spec.name for spec in specs]
    if len(set(names)) != len(names):
        raise ValueError(f"--spec: {names} names a spec twice")
    if len(specs) > 1 and not args.out:
        raise ValueError(f"--spec {' --spec '.join(args.spec)}: several specs run on one root; give --out")
    if args.report_to and not args.report:
        raise ValueError(f"--report-to {args.report_to}: only with --report (a run writes to <out>/reports/)")
    for flag, used in (("--detach", args.detach), ("--slurm-*", bool(slurm_overrides(args)))):
        if used and args.executor != "slurm":
            raise ValueError(f"{flag}: only with --executor slurm")
    if sum(map(bool, (args.status, args.cancel, args.report, args.dry_run))) > 1:
        raise ValueError("give one of --status, --cancel, --report, --dry-run")
    root = Path(args.out or Path("runs/grid") / specs[0].name)
    if args.executor == "slurm" or args.status or args.cancel:
        root = root.resolve()  # the jobs run elsewhere: their paths must not depend on a working directory
    fulls = [GridPlan(spec, root) for spec in specs]  # the reports always read every seed on disk
    plans = []
    for spec, full in zip(specs, fulls, strict=True):
        seeds = parse_seeds(args.seeds, spec.seeds)
        plans.append(full if seeds == spec.seeds else GridPlan(dataclasses.replace(spec, seeds=seeds), root))
    plan = plans[0] if len(plans) == 1 else UnionPlan(plans)

    latency = None if args.dry_run else read_latency(args.latency)  # read once; a bad file fails now
    archived: frozenset[str] = frozenset()
    if args.archive:  # every spec's cells, all seeds: the archive is checked before any work
        archived = frozenset(j.name for full in fulls for j in restorable(full, args.archive))

    def out_dir(full: GridPlan) -> Path:
        return Path(args.report_to) / full.spec.name if args.report_to else report_dir(full)

    def report() -> None:
        for full in fulls:
            write_report(full, latency, out_dir(full))
            if args.archive:
                save_cells(full, args.archive)

    if args.status or args.cancel:
        executor = make_executor(_recorded_executor(root, args.executor), plan, lanes=args.lanes)
        if args.cancel:
            cancelled = executor.cancel()
            print(f"cancelled {len(cancelled)} job(s)" + "".join(f"\n  {c}" for c in cancelled))
        else:
            print(format_status(executor.status(), root))
        return 0
    if args.dry_run:
        if archived:
            print(f"{len(archived)} cell(s) would be restored from {args.archive}, not run")
        for p in plans:
            print_plan(p, args.lanes, archived)
        if len(plans) > 1:
            print(f"together: {_to_run(plan, args.lanes, archived)}")
        return 0
    if archived:
        with root_lock(root):  # not under a runner's feet
            n = sum(len(restore_cells(full, args.archive)) for full in fulls)
        print(f"restored {n} cell(s) from {args.archive} into {root}")
    if args.report:
        report()
        for full in fulls:  # incomplete cells are listed in the report, not an error
            print((out_dir(full) / "results.md").read_text())
        return 0
    root.mkdir(parents=True, exist_ok=True)
    for p in plans:
        print_plan(p, args.lanes)
    executor = make_executor(
        args.executor,
        plan,
        lanes=args.lanes,
        on_cell=report,
        detach=args.detach,
        resources=slurm_overrides(args),
    )
    status = executor.run()
    if args.detach:
        print(
            f"submitted {len(status['submitted'])} job(s), {len(status['waiting'])} queued or running; "
            f"follow with: robot-dift grid {' '.join(f'--spec {s}' for s in args.spec)} --out {root} --status"
        )
        return 0
    write_status(root, {"specs": names, "seeds": args.seeds or "all", "executor": args.executor, **status})
    report()
    for full in fulls:
        print((report_dir(full) / "results.md").read_text())
    if status["failed"]:
        print(f"{len(status['failed'])} job(s) failed: {', '.join(status['failed'])}; see {root / 'logs'}")
        return 1
    return 0


def slurm_overrides(args: argparse.Namespace) -> dict:
    """The `--slurm-<field>` values given (every job kind takes them over its spec's resources)."""
    given = {f: getattr(args, f"slurm_{f}", None) for f in RESOURCE_FIELDS if f != "extra"}
    given = {k: v for k, v in given.items() if v is not None}
    if args.slurm_extra:
        extra = {}
        for text in args.slurm_extra:
            key, sep, value = text.partition("=")
            if not sep or not key:
                raise ValueError(
                    f"--slurm-extra {text!r}: give OPTION=VALUE, e.g. --slurm-extra exclude=node13"
                )
            extra[key] = value
        given["extra"] = extra
    return given


def _recorded_executor(root: Path, asked: str) -> str:
    """--status / --cancel on a root that Slurm ran read Slurm's records whatever --executor says."""
    if (root / "slurm" / "jobs.json").is_file():
        return "slurm"
    status = root / "run_status.json"
    if status.is_file():
        return json.loads(status.read_text()).get("executor", asked)
    return asked


def register_cli(subparsers) -> None:
    p = subparsers.add_parser(
        "grid",
        help=__doc__.splitlines()[0],
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--spec",
        required=True,
        action="append",
        help="a grid TOML file or a shipped spec name (e.g. cpu-table1); repeat to run several on one --out",
    )
    p.add_argument("--out", help="grid root (default runs/grid/<spec name>); specs may share one")
    p.add_argument("--lanes", type=int, default=2, help="jobs run in parallel, one core each (default 2)")
    p.add_argument(
        "--dry-run", action="store_true", help="print the plan and its estimated time, run nothing"
    )
    p.add_argument(
        "--report", action="store_true", help="rebuild the tables from the records on disk, run nothing"
    )
    p.add_argument(
        "--report-to",
        metavar="DIR",
        help="with --report: write each spec's report to DIR/<spec name>/ instead of <out>/reports/",
    )
    p.add_argument(
        "--seeds", help="run only these of the spec's training seeds, comma-separated (default: all)"
    )
    p.add_argument(
        "--archive",
        metavar="DIR",
        help="keep each finished cell's records in DIR (a folder to commit) and restore from it the "
        "cells the root lacks, so a fresh root resumes (see robot_dift.grid.archive)",
    )
    p.add_argument(
        "--latency",
        action="append",
        help="a `robot-dift bench latency` JSON for the latency column (repeat to join several runs' rows)",
    )
    p.add_argument(
        "--executor",
        choices=EXECUTORS,
        default="local",
        help="who runs the jobs: local (lanes of subprocesses here, default) or slurm (submitit; see "
        "docs/cluster.md)",
    )
    p.add_argument(
        "--detach",
        action="store_true",
        help="with --executor slurm: submit the whole graph (afterok dependencies) and return",
    )
    p.add_argument(
        "--status",
        action="store_true",
        help="every job's state (done, queued, running, failed, not started), Slurm id, node, wall, log",
    )
    p.add_argument("--cancel", action="store_true", help="cancel the grid's queued and running Slurm jobs")
    types = {"cpus": int, "gpus": int, "nodes": int, "tasks_per_node": int, "time_min": int, "mem_gb": float}
    for f in RESOURCE_FIELDS:
        if f == "extra":
            continue
        p.add_argument(
            f"--slurm-{f.replace('_', '-')}",
            dest=f"slurm_{f}",
            type=types.get(f, str),
            metavar={"mem_gb": "GB", "time_min": "MIN"}.get(f, "N" if f in types else "NAME"),
            help=f"every job's {f}, over the spec's [resources.<kind>]",
        )
    p.add_argument(
        "--slurm-extra",
        action="append",
        metavar="OPTION=VALUE",
        help="an sbatch option for every job, over the spec's resources extra (repeat)",
    )
    p.set_defaults(func=run)
