"""Training throughput with and without the frozen-feature caches -> JSON + a table.

    python -m robot_dift.bench.train_speed --data runs/quickstart/demos/pretrain.hdf5 \
        --sd-source runs/quickstart/teacher --backbone runs/quickstart/stage1/backbone_ema \
        --stage2-data runs/quickstart/demos/target.hdf5 --out runs/bench/train_speed.json
    robot-dift bench train --data demos.hdf5 --out train_speed.json        (tiny random teacher)

Each row builds the stage's model and dataset exactly as `robot-dift train` does (`build_train_module`,
`_datasets`, `collate_windows`, Adam + grad clip) and times optimiser steps on
keyed batches, one process:

  * stage1 / latents   Stage I with the VAE latents cached per frame (the training default)
  * stage1 / none      Stage I encoding every image with the VAE in every step
  * stage2 / student_maps, stage2 / none   Stage II on a frozen --backbone (needs --backbone)
  * reference          Stage II with Diffusion Policy's ResNet-18-GN encoder (--resnet-width)

Per row: median and p90 step seconds after --warmup steps, samples/s, and the one-time data
preparation (cache building into a fresh folder, so it is paid here; the training default reuses
a cache keyed by dataset and weights). Ratios: cached vs uncached samples/s, and the number of
steps after which the cache has paid for its own building. Use --threads 1 on a loaded machine.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch


def _measure(cfg, steps: int, warmup: int) -> dict:
    from accelerate import Accelerator

    from robot_dift.data import open_dataset
    from robot_dift.data.windows import collate_windows
    from robot_dift.train.loop import _datasets, build_train_module, global_batch_indices

    accelerator = Accelerator(cpu=True)
    readers = [open_dataset(p) for p in cfg.data]
    module, cameras = build_train_module(cfg, readers)
    t = time.perf_counter()
    dataset, mode = _datasets(cfg, module.policy, readers, cameras, accelerator, progress=False)
    prep = time.perf_counter() - t
    params = [p for p in module.parameters() if p.requires_grad]
    optimizer = torch.optim.Adam(params, lr=cfg.lr)
    module.train()
    times = []
    for step in range(warmup + steps):
        indices = global_batch_indices(step, len(dataset), cfg.batch_size, cfg.seed)
        t = time.perf_counter()
        batch = collate_windows([dataset[int(i)] for i in indices])
        loss, _ = module(batch, step, list(range(cfg.batch_size)))
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        if step >= warmup:
            times.append(time.perf_counter() - t)
    med = float(np.median(times))
    return {
        "stage": cfg.stage,
        "encoder": cfg.encoder,
        "feature_cache": mode,
        "batch_size": cfg.batch_size,
        "noise_samples_per_obs": cfg.noise_samples_per_obs,
        "steps_timed": steps,
        "median_step_s": med,
        "p90_step_s": float(np.percentile(times, 90)),
        "samples_per_s": cfg.batch_size / med,
        "data_prep_s": prep,
        "trainable_params": sum(p.numel() for p in params),
    }


def _cached_and_not(stage: str, cached: str, data: tuple[str, ...], batch: int, **source) -> list:
    """The (name, TrainConfig fields) rows of one stage with its feature cache on, then off."""
    return [
        (f"{stage}/{name}", dict(stage=stage, data=data, feature_cache=on, batch_size=batch, **source))
        for name, on in ((cached, True), ("none", False))
    ]


def run_bench(args: argparse.Namespace) -> dict:
    from robot_dift.train.loop import TrainConfig

    torch.set_num_threads(args.threads)
    common = dict(
        preset=args.preset,
        cameras=tuple(args.cameras.split(",")) if args.cameras else None,
        image_size=args.size,
        use_state=args.state,
        noise_samples_per_obs=args.noise_samples,
        tracker="none",
        seed=0,
    )
    rows: dict[str, dict] = {}
    with tempfile.TemporaryDirectory() as tmp:
        plan = _cached_and_not(
            "stage1", "latents", tuple(args.data), args.stage1_batch, sd_source=args.sd_source
        )
        data2 = tuple(args.stage2_data or args.data)
        if args.backbone:
            plan += _cached_and_not(
                "stage2", "student_maps", data2, args.stage2_batch, backbone_dir=args.backbone
            )
        plan.append(
            (
                "reference",
                dict(
                    stage="stage2",
                    data=data2,
                    encoder="dp_resnet",
                    resnet_width=args.resnet_width,
                    batch_size=args.stage2_batch,
                ),
            )
        )
        for i, (name, kw) in enumerate(plan):
            cfg = TrainConfig(out=f"{tmp}/run{i}", cache_dir=f"{tmp}/cache{i}", **common, **kw)
            print(f"[bench train] {name} ...", flush=True)
            rows[name] = _measure(cfg, args.steps, args.warmup)
            print(
                f"[bench train] {name}: {rows[name]['samples_per_s']:.1f} samples/s "
                f"(data prep {rows[name]['data_prep_s']:.0f} s)",
                flush=True,
            )
    ratios = {}
    for stage, cached in (("stage1", "latents"), ("stage2", "student_maps")):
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
        "machine": {"platform": platform.platform(), "torch": torch.__version__, "threads": args.threads},
        "args": {k: v for k, v in vars(args).items() if k != "func"},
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
    from robot_dift.io_utils import write_json_atomic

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
    from robot_dift.cli import main as cli_main

    return cli_main(["bench", "train", *(argv if argv is not None else sys.argv[1:])])


if __name__ == "__main__":
    raise SystemExit(main())
