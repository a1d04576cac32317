"""`robot-dift distill-latent-encoder`: a TAESD-style latent encoder distilled from the SD VAE.

    robot-dift distill-latent-encoder --data demos.hdf5 --random-frames 3000 --out runs/taesd --time-budget 300
    robot-dift train stage2 --data demos.hdf5 --out runs/s2 \\
        --encoder-opt latent_encoder=tiny --encoder-opt latent_encoder_source=runs/taesd

`--preset` picks the default `--sd-source` (tiny: the tiny random folder; paper: SD2.1) and image
size; the same command runs unchanged on SD2.1's VAE. See robot_dift.latent.distill for the recipe.
"""

from __future__ import annotations

import argparse
import json

from robot_dift.latent import distill as D
from robot_dift.latent import swap


def _config(args: argparse.Namespace):
    from robot_dift.presets import get_preset, sd_source
    from robot_dift.train.runner import RunConfig

    preset = get_preset(args.preset)
    run = RunConfig(
        out=str(args.out),
        steps=args.steps,
        seed=args.seed,
        log_every=args.log_every,
        save_every=args.save_every,
        time_budget_s=args.time_budget,
        tracker="none",
        num_threads=args.threads,
    )
    return D.LatentDistillConfig(
        sd_source=sd_source(preset, args.sd_source),
        run=run,
        data=tuple(args.data or ()),
        random_frames=args.random_frames,
        random_tasks=tuple(t for t in args.random_tasks.split(",") if t) if args.random_tasks else None,
        image_size=args.image_size or (None if args.sd_source else preset.image_size),
        frame_stride=args.frame_stride,
        width=args.width,
        init=args.init,
        batch_size=args.batch_size,
        lr=args.lr,
        mixed_precision={"fp32": "no"}.get(args.precision, args.precision),
    )


def run(args: argparse.Namespace) -> int:
    report = D.distill_latent_encoder(_config(args), resume=args.resume, progress=not args.quiet)
    summary = {
        k: report[k] for k in ("held_out", "map_cosine", "encoder_cpu_ms_2_frames", "steps", "latent_encoder")
    }
    print(json.dumps(summary, indent=2))
    return 0


def register_cli(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "distill-latent-encoder",
        help="distil a TAESD-style fast latent encoder from the SD VAE",
        description=__doc__ + "\n" + (D.__doc__ or ""),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--out", required=True, help="run folder (the encoder goes to OUT/latent_encoder/)")
    p.add_argument("--preset", choices=("tiny", "paper"), default="tiny", help="default --sd-source and size")
    p.add_argument("--sd-source", help="latent-diffusion folder or hub id whose vae/ is distilled")
    p.add_argument("--data", action="append", help="robomimic HDF5 / LeRobot dataset (repeatable)")
    p.add_argument(
        "--random-frames", type=int, default=0, help="frames of random MetaWorld layouts (default 0)"
    )
    p.add_argument("--random-tasks", help="comma-separated MetaWorld tasks for --random-frames")
    p.add_argument("--image-size", type=int, help="frame side (default: the preset's / the VAE's, <= 256)")
    p.add_argument("--frame-stride", type=int, default=1, help="every N-th dataset frame (default 1)")
    p.add_argument("--width", type=int, default=D.TAESD_WIDTH, help="AutoencoderTiny channels (TAESD: 64)")
    p.add_argument("--init", help="start from this AutoencoderTiny folder / hub id (e.g. madebyollin/taesd)")
    p.add_argument("--steps", type=int, default=2000, help="optimiser steps (default 2000)")
    p.add_argument("--batch-size", type=int, default=32, help="frames per step (default 32)")
    p.add_argument("--lr", type=float, default=1e-3, help="Adam learning rate, linear decay to 0.1x")
    p.add_argument(
        "--precision",
        choices=("auto", "fp32", "bf16"),
        default="auto",
        help="autocast; auto (default) is fp32, the recipe's precision; bf16 is emulated and slow on a CPU without "
        "AVX512-BF16/AMX",
    )
    p.add_argument("--time-budget", type=float, help="stop after this many seconds of training (then export)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, help="torch threads")
    p.add_argument("--log-every", type=int, default=20)
    p.add_argument("--save-every", type=int, default=200)
    p.add_argument("--resume", action="store_true", help="continue from OUT's newest checkpoint")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=run)

    s = subparsers.add_parser(
        "swap-latent-encoder",
        help="put a fast latent encoder into a trained Robot-DIFT policy (no retraining)",
        description=swap.__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    s.add_argument("--policy", required=True, help="a saved Robot-DIFT policy folder (or hub id)")
    s.add_argument(
        "--latent-encoder",
        required=True,
        help="a `distill-latent-encoder` run folder, an AutoencoderTiny (TAESD) folder, or a hub id",
    )
    s.add_argument("--out", required=True, help="the new policy folder")
    s.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    s.set_defaults(func=run_swap)


def run_swap(args: argparse.Namespace) -> int:
    out = swap.swap_latent_encoder(args.policy, args.latent_encoder, args.out, overwrite=args.overwrite)
    print(f"wrote {out} (latent_encoder=tiny from {args.latent_encoder})")
    return 0
