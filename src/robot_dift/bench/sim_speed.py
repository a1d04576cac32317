"""Simulator, demonstration and evaluation throughput on this machine -> JSON + a table.

    python -m robot_dift.bench.sim_speed --out runs/bench/sim_speed.json
    python -m robot_dift.bench.sim_speed --out sim.json --eval-policy runs/policy --eval-episodes 10

Measures, for MetaWorld with two camera views (corner + gripperPOV):
  * environment steps per second (physics + both renders + observation dict) at each --sizes,
    with each --workers count of single-threaded processes stepping at once (aggregate over the
    common window, all released together by a barrier), plus physics-only steps/s; CPU ms per
    step is recorded too, a figure that other load on the machine does not inflate;
  * demonstration generation (scripted experts, `generate_demos`) in episodes per minute;
  * closed-loop evaluation (`evaluate`) in episodes per minute for --eval-policy: a saved policy
    directory, or "scripted-expert" (the default: the loop's own cost with a free policy).
`measure_eval_speed(policy_factory, ...)` is the hook for timing any policy.
"""

from __future__ import annotations

import argparse
import os
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import functools

import numpy as np  # noqa: E402

from robot_dift.bench.harness import Timer, bench_main, describe_machine, load_1min, timed_evaluate  # noqa: E402
from robot_dift.eval.expert_policy import ScriptedExpertPolicy
from robot_dift.io_utils import write_json_atomic
from robot_dift.policy import load_policy
from robot_dift.sim import _workers  # noqa: E402
from robot_dift.sim.base import EnvConfig
from robot_dift.sim.demos import DemoConfig, generate_demos
from robot_dift.sim.registry import make_env

BENCH_TASK = "peg-insert-side-v3"
CAMERAS = ("corner", "gripperPOV")


# ---------------------------------------------------------------------------- env steps/s
def _step_loop(task: str, size: int, steps: int, render: bool, barrier=None, seed: int = 0) -> dict:
    """Step one env `steps` times with random actions (after 20 warm-up steps); returns timings."""

    env = make_env(EnvConfig(task, cameras=CAMERAS, image_size=size, render_images=render, max_steps=500))
    rng = np.random.default_rng(seed)
    env.reset(options={"episode": seed})
    for _ in range(20):
        env.step(rng.uniform(-1, 1, 4).astype(np.float32))
    if barrier is not None:
        barrier.wait()
    with Timer() as t:
        for _ in range(steps):
            _, _, _, truncated, _ = env.step(rng.uniform(-1, 1, 4).astype(np.float32))
            if truncated:
                env.reset()
    env.close()
    return {"start": t.start, "end": t.end, "steps": steps, "cpu": t.cpu_seconds}


_BARRIER = None


def _pool_init(barrier) -> None:
    global _BARRIER
    _workers.limit_threads(1)
    _BARRIER = barrier


def _pool_job(args) -> dict:
    task, size, steps, render, seed = args
    return _step_loop(task, size, steps, render, _BARRIER, seed)


def measure_env_steps(
    size: int, workers: int, steps: int, render: bool = True, task: str = BENCH_TASK
) -> dict:
    """Aggregate env steps/s of `workers` single-threaded worker processes stepping at once.

    One worker runs in a spawned process too, so that 1 vs N compares like with like (the
    in-process default lets Mesa's llvmpipe use every core for rendering).
    """
    ctx = _workers.mp_context("spawn")
    barrier = ctx.Barrier(workers)
    with (
        _workers.worker_environment(1),
        ctx.Pool(workers, initializer=_pool_init, initargs=(barrier,)) as pool,
    ):
        results = pool.map(_pool_job, [(task, size, steps, render, i) for i in range(workers)], chunksize=1)
    window = max(r["end"] for r in results) - min(r["start"] for r in results)
    return {
        "steps_per_s": workers * steps / window,
        "per_worker_steps_per_s": [r["steps"] / (r["end"] - r["start"]) for r in results],
        "ms_per_step": 1e3 * window / steps,
        "cpu_ms_per_step": [1e3 * r["cpu"] / r["steps"] for r in results],
    }


# ---------------------------------------------------------------------------- demos / eval
def measure_demo_speed(tasks: Sequence[str], episodes: int, size: int, workers: int) -> dict:
    """Scripted-expert demonstrations: attempts simulated and written per minute (end to end)."""

    with tempfile.TemporaryDirectory() as tmp:
        config = DemoConfig(
            tasks=tuple(tasks),
            episodes=episodes,
            out=str(Path(tmp) / "demos.hdf5"),
            image_size=size,
            workers=workers,
        )
        with Timer() as t:
            summary = generate_demos(config, progress=False)
        seconds = t.seconds
        size_mb = Path(config.out).stat().st_size / 2**20
    attempts = sum(s["attempts"] for s in summary["tasks"].values())
    return {
        "episodes_per_minute": 60.0 * attempts / seconds,
        "attempts": attempts,
        "kept": summary["demos"],
        "samples": summary["samples"],
        "samples_per_s": summary["samples"] / seconds,
        "seconds": seconds,
        "file_mb": size_mb,
    }


def measure_eval_speed(
    policy_factory: Callable[[], object],
    tasks: Sequence[str],
    episodes: int,
    workers: int = 1,
    max_steps: int | None = None,
    image_size: int | None = None,
) -> dict:
    """Closed-loop evaluation episodes per minute for the policy `policy_factory` builds (end to
    end, including policy loading and env creation), and the success rate reached."""
    result, records, seconds = timed_evaluate(
        policy_factory,
        tasks,
        episodes=episodes,
        workers=workers,
        max_steps=max_steps,
        image_size=image_size,
    )
    steps = sum(r["steps"] for r in records)
    calls = sum(r["policy_calls"] for r in records)
    return {
        "episodes_per_minute": 60.0 * len(records) / seconds,
        "episodes": len(records),
        "success_rate": result["average"],
        "env_steps": steps,
        "policy_calls": calls,
        "ms_per_env_step": 1e3 * sum(r["seconds"] for r in records) / max(steps, 1),
        "seconds": seconds,
    }


# ---------------------------------------------------------------------------- script
def run(args: argparse.Namespace) -> dict:
    sizes = [int(s) for s in args.sizes.split(",")]
    worker_counts = [int(w) for w in args.workers.split(",")]
    out: dict = {
        "machine": {
            **describe_machine("cpu_capability", "native_bf16", cpus="cpu_count", platform="platform"),
            "mujoco_gl": os.environ.get("MUJOCO_GL"),
        },
        "task": BENCH_TASK,
        "cameras": list(CAMERAS),
        "env_steps": [],
        "demos": [],
        "eval": [],
    }
    out["machine"]["loadavg_1min_at_start"] = load_1min()
    out["physics_only"] = measure_env_steps(sizes[0], 1, args.steps, render=False)
    for size in sizes:
        for workers in worker_counts:
            r = measure_env_steps(size, workers, args.steps)
            out["env_steps"].append({"size": size, "workers": workers, **r})
            print(f"env steps: {size} px, {workers} worker(s): {r['steps_per_s']:.1f} steps/s", flush=True)
    demo_tasks = args.demo_tasks.split(",")
    for workers in worker_counts:
        r = measure_demo_speed(demo_tasks, args.demo_episodes, args.demo_size, workers)
        out["demos"].append({"size": args.demo_size, "workers": workers, "tasks": demo_tasks, **r})
        print(f"demos: {workers} worker(s): {r['episodes_per_minute']:.1f} episodes/min", flush=True)
    if args.eval_policy:
        if args.eval_policy == "scripted-expert":
            factory = functools.partial(ScriptedExpertPolicy, n_action_steps=1, image_size=args.demo_size)
        else:
            factory = functools.partial(load_policy, str(Path(args.eval_policy).resolve()))
        for workers in worker_counts:
            r = measure_eval_speed(factory, demo_tasks, args.eval_episodes, workers)
            out["eval"].append({"policy": args.eval_policy, "workers": workers, "tasks": demo_tasks, **r})
            print(
                f"eval ({args.eval_policy}): {workers} worker(s): {r['episodes_per_minute']:.1f} episodes/min",
                flush=True,
            )
    out["machine"]["loadavg_1min_at_end"] = load_1min()
    return out


def format_table(result: dict) -> str:
    lines = [f"MetaWorld {result['task']}, cameras {'+'.join(result['cameras'])}", ""]
    lines.append(f"{'measure':<34}{'workers':>8}{'value':>12}  unit")
    lines.append("-" * 66)

    def cpu(r: dict) -> str:
        return f" ({np.mean(r['cpu_ms_per_step']):.1f} CPU ms/step per worker)"

    p = result["physics_only"]
    lines.append(f"{'env steps, physics only':<34}{1:>8}{p['steps_per_s']:>12.1f}  steps/s" + cpu(p))
    for r in result["env_steps"]:
        lines.append(
            f"{'env steps, 2 views @ ' + str(r['size']) + ' px':<34}{r['workers']:>8}{r['steps_per_s']:>12.1f}  steps/s"
            + cpu(r)
        )
    for r in result["demos"]:
        lines.append(
            f"{'demo generation @ ' + str(r['size']) + ' px':<34}{r['workers']:>8}{r['episodes_per_minute']:>12.1f}  episodes/min"
        )
    for r in result["eval"]:
        lines.append(
            f"{'eval (' + r['policy'][-16:] + ')':<34}{r['workers']:>8}{r['episodes_per_minute']:>12.1f}  episodes/min"
        )
    one = {r["size"]: r["steps_per_s"] for r in result["env_steps"] if r["workers"] == 1}
    for r in result["env_steps"]:
        if r["workers"] > 1 and r["size"] in one:
            lines.append(
                f"scaling @ {r['size']} px: {r['workers']} workers = {r['steps_per_s'] / one[r['size']]:.2f}x one worker"
            )
    return "\n".join(lines)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, help="JSON file to write")
    p.add_argument(
        "--steps", type=int, default=300, help="timed env steps per worker and setting (default 300)"
    )
    p.add_argument("--sizes", default="128,256", help="image sizes in px (default 128,256)")
    p.add_argument("--workers", default="1,2", help="worker counts (default 1,2)")
    p.add_argument(
        "--demo-tasks",
        default="button-press-topdown-v3,peg-insert-side-v3",
        help="tasks for demo/eval timing",
    )
    p.add_argument(
        "--demo-episodes", type=int, default=4, help="demonstrations per task for the demo timing (default 4)"
    )
    p.add_argument(
        "--demo-size", type=int, default=128, help="image size of the demo / eval timing (default 128)"
    )
    p.add_argument(
        "--eval-policy",
        default="scripted-expert",
        help="policy dir or 'scripted-expert'; '' skips eval timing",
    )
    p.add_argument("--eval-episodes", type=int, default=4, help="evaluation episodes per task (default 4)")


def run_cli(args: argparse.Namespace) -> int:
    result = run(args)
    path = Path(args.out)
    write_json_atomic(path, result)
    print(format_table(result))
    print(f"\nwrote {path}")
    return 0


def register_cli(subparsers) -> None:
    p = subparsers.add_parser(
        "sim", help="MetaWorld env steps/s, demo and eval episodes/min", description=__doc__.split("\n\n")[0]
    )
    add_arguments(p)
    p.set_defaults(func=run_cli)


def main(argv: Sequence[str] | None = None) -> int:
    return bench_main("sim", argv)


if __name__ == "__main__":
    raise SystemExit(main())
