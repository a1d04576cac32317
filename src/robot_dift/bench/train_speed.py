"""Training throughput with and without the frozen-feature caches -> JSON + a table.

    robot-dift bench train --data runs/quickstart/demos/pretrain.hdf5 --sd-source runs/quickstart/teacher \
        --backbone runs/quickstart/stage1/backbone_ema --stage2-data runs/quickstart/demos/target.hdf5 \
        --out runs/bench/train_speed.json
    robot-dift bench train --data demos.hdf5 --out train_speed.json        (tiny random teacher)

Each row IS a `robot-dift train` run (`train.stages.TrainJob`: the same config resolution, model,
datasets and caches, and the step runner's own step - keyed batch, loss, backward, grad clip,
Adam, EMA, LR schedule) for --warmup + --steps steps into a fresh folder, one process; the step
times are read from its metrics (one line per step), so the benchmark cannot drift from training:

  * stage1 / inputs    Stage I with the VAE latents cached per frame (the training default)
  * stage1 / none      Stage I encoding every image with the VAE in every step
  * stage2 / maps, stage2 / none   Stage II on a frozen --backbone (needs --backbone)
  * reference          Stage II with Diffusion Policy's ResNet-18-GN encoder (--resnet-width), from scratch

Per row: median and p90 step seconds after --warmup steps, samples/s, and the one-time data
preparation (cache building into a fresh folder, so it is paid here; training reuses a cache keyed
by dataset and weights). Ratios: cached vs uncached samples/s, and the number of steps after which
the cache has paid for its own building. Use --threads 1 on a loaded machine.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np
import torch

from robot_dift.bench.harness import bench_main, command_line, describe_machine, sample_stats
from robot_dift.io_utils import write_json_atomic


def _measure(cfg, steps: int, warmup: int) -> dict:
    from robot_dift.train.stages import TrainJob  # lazy: keeps 'bench --help' free of transformers/diffusers

    job = TrainJob(cfg, progress=False)
    summary = job.run()
    rows = [
        json.loads(x) for x in (Path(cfg.run.out) / "metrics.jsonl").read_text().splitlines() if x.strip()
    ]
    loop = np.array([0.0] + [r["loop_s"] for r in rows])
    times = np.diff(loop)[warmup:]  # one step each (log_every = 1)
    params = [p for p in job.accelerator.unwrap_model(job.module).parameters() if p.requires_grad]
    stats = sample_stats(times, "median", "p90")
    med = float(stats["median"])
    return {
        "stage": cfg.stage,
        "encoder": cfg.policy.encoder.name,
        "feature_cache": summary["feature_cache"],
        "batch_size": cfg.optim.batch_size,
        "noise_samples_per_obs": cfg.policy.head.noise_samples_per_obs,
        "steps_timed": len(times),
        "median_step_s": med,
        "p90_step_s": float(stats["p90"]),
        "samples_per_s": cfg.optim.batch_size / med,
        "data_prep_s": summary["data_prep_s"],
        "trainable_params": sum(p.numel() for p in params),
    }


def run_bench(args: argparse.Namespace) -> dict:
    from robot_dift.presets import resolve_train  # lazy: keeps 'bench --help' free of transformers/diffusers

    torch.set_num_threads(args.threads)
    common = {
        "run.steps": args.warmup + args.steps,
        "run.log_every": 1,
        "run.save_every": 10**9,
        "run.tracker": "none",
        "run.seed": 0,
        "run.num_threads": args.threads,
        "policy.use_state": args.state,
        "policy.head.noise_samples_per_obs": args.noise_samples,
        **({"data.cameras": tuple(args.cameras.split(","))} if args.cameras else {}),
        **({"policy.image_size": args.size} if args.size else {}),
    }
    data2 = tuple(args.stage2_data or args.data)
    plan = []
    for name, on in (("inputs", True), ("none", False)):
        plan.append(
            (
                f"stage1/{name}",
                "stage1",
                tuple(args.data),
                args.stage1_batch,
                on,
                {"encoder_source": args.sd_source},
            )
        )
    if args.backbone:
        for name, on in (("maps", True), ("none", False)):
            plan.append(
                (f"stage2/{name}", "stage2", data2, args.stage2_batch, on, {"encoder_source": args.backbone})
            )
    plan.append(
        (
            "reference",
            "stage2",
            data2,
            args.stage2_batch,
            True,
            {
                "encoder": "resnet18-gn",
                "encoder_fields": {"width": args.resnet_width},
                "readout_kind": "native",
            },
        )
    )
    rows: dict[str, dict] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for i, (name, stage, data, batch, cache, kw) in enumerate(plan):
            overrides = {
                **common,
                "optim.batch_size": batch,
                "data.feature_cache": cache,
                "data.cache_dir": f"{tmp}/cache{i}",
            }
            cfg = resolve_train(stage, args.preset, data=data, out=f"{tmp}/run{i}", overrides=overrides, **kw)
            print(f"[bench train] {name} ...", flush=True)
            rows[name] = _measure(cfg, args.steps, args.warmup)
            print(
                f"[bench train] {name}: {rows[name]['samples_per_s']:.1f} samples/s "
                f"(data prep {rows[name]['data_prep_s']:.0f} s)",
                flush=True,
            )
    ratios = {}
    for stage, cached in (("stage1", "inputs"), ("stage2", "maps")):
        a, b = rows.get(f"{stage}/{cached}"), rows.get(f"{stage}/none")
        if a and b:
            saved = b["median_step_s"] - a["median_step_s"]
            ratios[f"{stage}_cache_vs_no_cache"] = a["samples_per_s"] / b["samples_per_s"]
            ratios[f"{stage}_cache_break_even_steps"] = (
                (a["data_prep_s"] - b["data_prep_s"]) / saved if saved > 0 else None
            )
    return {
        "rows": rows,
        "ratios": ratios,
        "machine": {
            **describe_machine("platform", "torch", "cpu_capability", "native_bf16"),
            "threads": args.threads,
        },
        "command": command_line(args),
        "args": {k: v for k, v in vars(args).items() if k not in ("func", "command_line")},
    }


def format_table(result: dict) -> str:
    lines = [
        f"{'run':<22}{'cache':<14}{'batch':>6}{'median s/step':>15}{'samples/s':>11}{'data prep s':>13}",
    ]
    for name, r in result["rows"].items():
        lines.append(
            f"{name:<22}{r['feature_cache']:<14}{r['batch_size']:>6}{r['median_step_s']:>15.3f}"
            f"{r['samples_per_s']:>11.1f}{r['data_prep_s']:>13.1f}"
        )
    for k, v in result["ratios"].items():
        lines.append(f"{k}: {'n/a' if v is None else f'{v:.2f}'}")
    return "\n".join(lines)


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    p = parser or argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--data", action="append", required=True, help="Stage I dataset (repeat for several)")
    p.add_argument("--stage2-data", action="append", help="Stage II / reference dataset (default: --data)")
    p.add_argument("--sd-source", help="Stage I teacher (default: the preset's)")
    p.add_argument("--backbone", help="Stage I export for the Stage II rows (omitted: no Stage II rows)")
    p.add_argument("--preset", default="tiny", choices=["tiny", "paper"])
    p.add_argument("--cameras", help="comma-separated (default: the dataset's)")
    p.add_argument("--size", type=int, help="image size (default: the preset's)")
    p.add_argument("--state", action="store_true", help="proprioception on")
    p.add_argument("--noise-samples", type=int, default=1)
    p.add_argument("--stage1-batch", type=int, default=16)
    p.add_argument("--stage2-batch", type=int, default=32)
    p.add_argument("--resnet-width", type=int, default=32)
    p.add_argument("--steps", type=int, default=10, help="timed steps per row")
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", required=True, help="JSON file")
    return p


def run_cli(args: argparse.Namespace) -> int:
    if args.steps < 1 or args.warmup < 0:
        raise ValueError(f"--steps must be >= 1 and --warmup >= 0, got {args.steps}, {args.warmup}")
    result = run_bench(args)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out, result)
    table = format_table(result)
    out.with_suffix(".md").write_text(table + "\n")
    print(table)
    print(json.dumps(result["ratios"], indent=1))
    return 0


def register_cli(subparsers) -> None:
    p = subparsers.add_parser(
        "train",
        help="Stage I / Stage II / reference samples/s with and without the feature caches",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    build_parser(p)
    p.set_defaults(func=run_cli)


def main(argv: list[str] | None = None) -> int:
    return bench_main("train", argv)


if __name__ == "__main__":
    raise SystemExit(main())
