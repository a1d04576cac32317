"""`robot-dift eval`: closed-loop evaluation of a saved policy (folder or hub id) or the scripted expert."""

from __future__ import annotations

import argparse
import functools
import sys
from pathlib import Path

from robot_dift.eval.rollout import DTYPES, EXPERT_POLICY, RESULTS_MD, evaluate
from robot_dift.eval.rollout import __doc__ as rollout_doc
from robot_dift.sim.suites import DEFAULT_SUITE, resolve_tasks


def register_cli(subparsers) -> None:
    p = subparsers.add_parser(
        "eval",
        help="closed-loop evaluation of a policy on a task suite",
        description=rollout_doc.split("\n\n")[0]
        + "\n\nResumable: re-run the same command after an interruption.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--policy", required=True, help=f"a saved policy directory, or {EXPERT_POLICY!r} (MetaWorld oracle)"
    )
    which = p.add_mutually_exclusive_group()
    which.add_argument(
        "--suite",
        help=f"a named suite (default {DEFAULT_SUITE} when --tasks is not given), e.g. mw-24, or "
        "libero-10 (pip install -e '.[libero]'; docs/benchmarks.md)",
    )
    which.add_argument("--tasks", help="comma-separated tasks, e.g. drawer-open-v3,peg-insert-side-v3")
    p.add_argument(
        "--episodes", type=int, default=50, help="evaluation episodes per task (default 50, the paper's)"
    )
    p.add_argument(
        "--seed", type=int, default=0, help="base seed of the evaluation layouts and policy noise (default 0)"
    )
    p.add_argument(
        "--workers", type=int, default=1, help="worker processes, each loading the policy once (default 1)"
    )
    p.add_argument(
        "--batch-episodes",
        type=int,
        default=8,
        help="episodes a worker runs at once, planned in one policy call (default 8; 1 = unbatched)",
    )
    p.add_argument(
        "--dtype",
        default="auto",
        choices=DTYPES,
        help="precision of the deployed path, cast once; auto (default) is fp32 on every device, so results "
        "do not depend on the machine's bf16 support (bf16 evaluates the bf16 deployed path)",
    )
    p.add_argument(
        "--size", type=int, default=None, help="render size in pixels (default: the policy's image_size)"
    )
    p.add_argument(
        "--max-steps",
        type=int,
        default=None,
        help="episode cap in env steps (default: MetaWorld 300, LIBERO 520, RoboCasa 500)",
    )
    p.add_argument(
        "--execute",
        type=int,
        default=None,
        help="actions executed per predicted chunk (default: the policy's Ta)",
    )
    p.add_argument("--video", action="store_true", help="write MP4 videos of the rollouts under OUT/videos")
    p.add_argument(
        "--video-episodes",
        type=int,
        default=None,
        help="with --video: only episodes below this index per task",
    )
    p.add_argument(
        "--device",
        default=None,
        help="move the policy to this torch device (default: as loaded; accelerate: the rank's)",
    )
    p.add_argument(
        "--name", default=None, help="policy name in the tables (default: the --policy folder name)"
    )
    p.add_argument("--out", required=True, help="output directory (episodes.jsonl, results.json, results.md)")
    p.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    suite = args.suite if args.suite or args.tasks else DEFAULT_SUITE
    try:
        tasks = resolve_tasks(suite=suite if not args.tasks else None, tasks=args.tasks)
    except ValueError as err:
        print(f"robot-dift eval: {err}", file=sys.stderr)
        return 2
    if args.policy == EXPERT_POLICY:
        from robot_dift.eval.expert_policy import ScriptedExpertPolicy

        factory = functools.partial(
            ScriptedExpertPolicy, n_action_steps=args.execute or 1, image_size=args.size or 128
        )
        name = args.name or EXPERT_POLICY
    else:
        from robot_dift.hub import WeightsUnavailableError, resolve_source
        from robot_dift.policy import load_policy

        try:
            path = resolve_source(args.policy, "--policy").resolve()
        except WeightsUnavailableError as err:
            print(f"robot-dift eval: {err} (or give {EXPERT_POLICY!r})", file=sys.stderr)
            return 2
        if not path.is_dir():
            print(
                f"robot-dift eval: --policy {args.policy!r} is not a directory (or {EXPERT_POLICY!r})",
                file=sys.stderr,
            )
            return 2
        factory = functools.partial(load_policy, str(path))
        name = args.name or (path.name if Path(args.policy).exists() else args.policy)
    try:
        result = evaluate(
            factory,
            tasks,
            episodes=args.episodes,
            seed=args.seed,
            out_dir=args.out,
            workers=args.workers,
            batch_episodes=args.batch_episodes,
            dtype=args.dtype,
            image_size=args.size,
            max_steps=args.max_steps,
            n_action_steps=args.execute,
            video=args.video,
            video_episodes=args.video_episodes,
            policy_name=name,
            device=args.device,
        )
    except ValueError as err:
        print(f"robot-dift eval: {err}", file=sys.stderr)
        return 2
    if result["run"]["rank"] == 0:
        print(Path(args.out, RESULTS_MD).read_text())
    return 0
