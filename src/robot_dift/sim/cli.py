"""`robot-dift demos`: the demonstration generator's command line.

    robot-dift demos --suite mw-cpu --episodes 20 --out demos.hdf5 --size 128 --workers 2

`robot_dift.sim.demos` simulates and writes the demonstrations; this module only parses and calls.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from robot_dift.sim.demos import COMPRESSIONS, EXTRA_OBS, DemoConfig, format_summary, generate_demos
from robot_dift.sim.demos import __doc__ as demos_doc
from robot_dift.sim.suites import DEFAULT_SUITE, resolve_tasks


def register_cli(subparsers) -> None:
    p = subparsers.add_parser(
        "demos",
        help="scripted-expert MetaWorld demonstrations -> robomimic HDF5",
        description=demos_doc.split("\n\n")[0]
        + "\n\nResumable: re-run the same command after an interruption.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    which = p.add_mutually_exclusive_group()
    which.add_argument(
        "--suite", help=f"a named suite (default {DEFAULT_SUITE} when --tasks is not given), e.g. mw-24"
    )
    which.add_argument(
        "--tasks", help="comma-separated MetaWorld v3 tasks, e.g. drawer-open-v3,button-press-v3"
    )
    p.add_argument("--episodes", type=int, required=True, help="successful demonstrations to keep per task")
    p.add_argument("--out", required=True, help="output .hdf5 file (robomimic layout)")
    p.add_argument(
        "--size", type=int, default=128, help="square image side in pixels (paper: 256; default 128)"
    )
    p.add_argument(
        "--cameras", default="corner,gripperPOV", help="comma-separated cameras (default corner,gripperPOV)"
    )
    p.add_argument(
        "--workers", type=int, default=1, help="worker processes (one per core is right; default 1)"
    )
    p.add_argument("--seed", type=int, default=0, help="base seed of the training layouts (default 0)")
    p.add_argument("--max-steps", type=int, default=300, help="episode length cap (default 300)")
    p.add_argument(
        "--steps-after-success",
        type=int,
        default=10,
        help="steps recorded after the first success (default 10)",
    )
    p.add_argument(
        "--max-attempts",
        type=int,
        default=None,
        help="attempts per task before giving up (default 2 x episodes + 10); exit code 1 if a task falls short",
    )
    p.add_argument(
        "--compression",
        choices=COMPRESSIONS,
        default="lzf",
        help="HDF5 compression of the images (default lzf)",
    )
    p.add_argument(
        "--keep-shards", action="store_true", help="keep the per-episode shards (to extend the dataset later)"
    )
    p.add_argument(
        "--no-next-obs",
        dest="next_obs",
        action="store_false",
        help="leave out data/demo_<i>/next_obs (about half the file); robomimic then needs load_next_obs=False",
    )
    p.add_argument(
        "--extra-obs",
        default="",
        help=f"comma-separated observation keys to record besides images and proprioception, of {EXTRA_OBS} "
        "(object_state: the objects' poses, what the oracle-state reference arm trains on)",
    )
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out file")
    p.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    suite = args.suite if args.suite or args.tasks else DEFAULT_SUITE
    try:
        tasks = resolve_tasks(suite=suite if not args.tasks else None, tasks=args.tasks)
        config = DemoConfig(
            tasks=tuple(tasks),
            episodes=args.episodes,
            out=args.out,
            image_size=args.size,
            cameras=tuple(c.strip() for c in args.cameras.split(",") if c.strip()),
            seed=args.seed,
            max_steps=args.max_steps,
            steps_after_success=args.steps_after_success,
            max_attempts=args.max_attempts,
            workers=args.workers,
            compression=args.compression,
            keep_shards=args.keep_shards,
            next_obs=args.next_obs,
            extra_obs=tuple(k.strip() for k in args.extra_obs.split(",") if k.strip()),
        )
        from robot_dift.sim.render import check_cameras  # heavy: mujoco; keeps `demos --help` fast

        check_cameras(config.cameras)
    except ValueError as err:
        print(f"robot-dift demos: {err}", file=sys.stderr)
        return 2
    if args.overwrite and Path(config.out).exists() and not config.shard_dir.exists():
        Path(config.out).unlink()
    summary = generate_demos(config)
    print(format_summary(summary))
    return 1 if any(s["short"] for s in summary["tasks"].values()) else 0
