"""`robot-dift bench eval`: closed-loop evaluation episodes/min, batched against unbatched, in one run.

    robot-dift bench eval --policy runs/quickstart/stage2/policy --out runs/bench/eval_speed.json
    robot-dift bench eval --policy runs/p --batches 1,8,16 --episodes 16 --workers 2 --out FILE.json

For the learned policy and for MetaWorld's scripted expert, on the same held-out layouts, rows:

    baseline       one episode at a time, every frame rendered (the evaluation before batching)
    batch=1        one episode at a time, only the frames a plan reads rendered
    batch=B        B episodes per worker planned in one policy call (each B of --batches)
    batch=B bf16   the same with the learned policy cast once to bf16 (each dtype of --dtypes
                   besides fp32); its 'episodes differing' column counts what the rounding changed

Each row is a full `robot_dift.eval.rollout.evaluate` (policy loading and env creation included)
into a fresh folder. The JSON has episodes/min per row, its speed-up over the baseline, the
success rate, whether every episode's record (success, steps, policy calls) equals the baseline's,
and the machine's load average before and after each row (other jobs slow every row alike only
if they run the whole time: read the load). A markdown table is written beside it.
"""

from __future__ import annotations

import argparse
import functools
from pathlib import Path

from robot_dift.bench.harness import describe_machine, load_1min, timed_evaluate
from robot_dift.constants import EVAL_PREFERS, PRECISIONS
from robot_dift.eval.expert_policy import ScriptedExpertPolicy
from robot_dift.hub import resolve_source
from robot_dift.io_utils import write_json_atomic, write_text_atomic
from robot_dift.policy import load_policy
from robot_dift.precision import resolve_precision
from robot_dift.sim.suites import resolve_tasks

DEFAULT_TASKS = "button-press-topdown-v3,peg-insert-side-v3"


def measure(
    factory,
    tasks,
    episodes: int,
    workers: int,
    batch: int,
    render: str,
    max_steps: int,
    seed: int,
    dtype: str = "fp32",
) -> dict:
    load_before = load_1min(2)
    result, records, seconds = timed_evaluate(
        factory,
        tasks,
        episodes=episodes,
        seed=seed,
        workers=workers,
        batch_episodes=batch,
        render=render,
        max_steps=max_steps,
        dtype=dtype,
    )
    keyed = {(r["task"], r["episode"]): (r["success"], r["steps"], r["policy_calls"]) for r in records}
    return {
        "batch_episodes": batch,
        "render": render,
        "dtype": dtype,
        # what eval's dtype resolved to here, and whether a bf16 row ran emulated (no AVX512-BF16/AMX)
        "precision": resolve_precision(dtype, "cpu", prefer=EVAL_PREFERS, what="dtype").as_dict(),
        "episodes": len(records),
        "seconds": round(seconds, 2),
        "episodes_per_minute": round(60.0 * len(records) / seconds, 2),
        "success_rate": result["average"],
        "env_steps": sum(r["steps"] for r in records),
        "policy_calls": sum(r["policy_calls"] for r in records),
        "loadavg_before": load_before,
        "loadavg_after": load_1min(2),
        "_records": keyed,
    }


def run_bench(args: argparse.Namespace) -> dict:
    tasks = resolve_tasks(tasks=args.tasks)
    batches = [int(b) for b in args.batches.split(",")]
    if any(b < 1 for b in batches):
        raise ValueError(f"--batches {args.batches!r}: every batch size must be >= 1")
    dtypes = [d.strip() for d in args.dtypes.split(",") if d.strip()]
    bad = [d for d in dtypes if d not in PRECISIONS]
    if bad or not dtypes:
        raise ValueError(f"--dtypes {args.dtypes!r}: each must be one of {', '.join(PRECISIONS)}")
    policies = {}
    if args.policy:
        policy_path = str(resolve_source(args.policy, "--policy").resolve())
        policies["policy"] = functools.partial(load_policy, policy_path)
    if not args.no_expert:
        policies["scripted-expert"] = functools.partial(
            ScriptedExpertPolicy, n_action_steps=8, n_obs_steps=2, image_size=args.expert_size
        )
    if not policies:
        raise ValueError("nothing to measure: give --policy DIR and/or leave the scripted expert on")
    out = {
        "machine": {
            **describe_machine("cpu_capability", "native_bf16", cpus="cpu_count", platform="platform"),
            "loadavg_at_start": load_1min(2),
        },
        "tasks": list(tasks),
        "episodes_per_task": args.episodes,
        "workers": args.workers,
        "max_steps": args.max_steps,
        "policy_path": args.policy,
        "results": {},
    }
    for name, factory in policies.items():
        rows = {}
        sizes = list(dict.fromkeys([1, *batches]))
        plan = [("baseline", 1, "all", "fp32")] + [(f"batch={b}", b, "needed", "fp32") for b in sizes]
        if name == "policy":  # the scripted expert has no weights to cast
            plan += [(f"batch={b} {d}", b, "needed", d) for d in dtypes if d != "fp32" for b in sizes]
        for label, batch, render, dtype in plan:
            r = measure(
                factory, tasks, args.episodes, args.workers, batch, render, args.max_steps, args.seed, dtype
            )
            rows[label] = r
            print(
                f"{name:<16}{label:<10} {r['episodes_per_minute']:8.1f} episodes/min  success {r['success_rate']}",
                flush=True,
            )
        base = rows["baseline"]
        for r in rows.values():
            r["speedup_vs_baseline"] = round(r["episodes_per_minute"] / base["episodes_per_minute"], 2)
            r["episodes_differing_from_baseline"] = sum(
                r["_records"][k] != v for k, v in base["_records"].items()
            )
        for r in rows.values():
            del r["_records"]
        out["results"][name] = rows
    return out


def format_table(out: dict) -> str:
    lines = [
        f"closed-loop evaluation speed: {len(out['tasks'])} tasks x {out['episodes_per_task']} episodes, "
        f"{out['workers']} worker(s), cap {out['max_steps']} steps; load at start {out['machine']['loadavg_at_start']}",
        "",
        "| policy | row | episodes/min | x baseline | success | episodes differing | load before/after |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, rows in out["results"].items():
        for label, r in rows.items():
            lines.append(
                f"| {name} | {label} | {r['episodes_per_minute']:.1f} | {r['speedup_vs_baseline']:.2f} | "
                f"{r['success_rate']:.2f} | {r['episodes_differing_from_baseline']} | "
                f"{r['loadavg_before']}/{r['loadavg_after']} |"
            )
    return "\n".join(lines) + "\n"


def run(args: argparse.Namespace) -> int:
    out = run_bench(args)
    path = Path(args.out)
    write_json_atomic(path, out)
    table = format_table(out)
    write_text_atomic(path.with_suffix(".md"), table)
    print(table)
    return 0


def register_cli(subparsers) -> None:
    p = subparsers.add_parser(
        "eval",
        help="closed-loop evaluation episodes/min: batched vs unbatched, learned policy and expert",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--policy", help="a saved policy folder (e.g. the quickstart's stage2/policy)")
    p.add_argument("--no-expert", action="store_true", help="skip the scripted-expert rows")
    p.add_argument(
        "--expert-size", type=int, default=64, help="render size of the expert's rows (default 64)"
    )
    p.add_argument("--tasks", default=DEFAULT_TASKS, help=f"comma-separated tasks (default {DEFAULT_TASKS})")
    p.add_argument("--episodes", type=int, default=16, help="held-out layouts per task per row (default 16)")
    p.add_argument("--workers", type=int, default=2, help="worker processes per row (default 2)")
    p.add_argument("--batches", default="8,16", help="batch sizes to measure besides 1 (default 8,16)")
    p.add_argument(
        "--dtypes",
        default="fp32",
        help="the learned policy's precisions, comma-separated (fp32, bf16, fp16); each besides fp32 "
        "adds its rows (the baseline stays fp32) (default fp32)",
    )
    p.add_argument("--max-steps", type=int, default=250, help="episode cap (default 250, the quickstart's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, help="output JSON (a .md table is written beside it)")
    p.set_defaults(func=run)
