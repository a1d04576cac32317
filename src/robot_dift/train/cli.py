"""`robot-dift train stage1|stage2`: the two training stages (paper S5.1) on one loop.

    robot-dift train stage1 --data demos.hdf5 --out runs/stage1              # CPU, tiny preset
    robot-dift train stage2 --backbone runs/stage1/backbone_ema --data target.hdf5 --out runs/stage2
    accelerate launch --multi_gpu --num_processes 8 -m robot_dift.cli train stage1 --preset paper \\
        --data /data/droid_lerobot --batch-size 256 --steps 300000 --mixed-precision bf16 --out runs/s1

Stage I ends by exporting the deployable backbone (<out>/backbone and <out>/backbone_ema: Student +
S2-FPN, no Teacher or projection heads); Stage II exports the EMA policy (<out>/policy) that
`robot-dift eval` and `robot-dift serve` load.
"""

from __future__ import annotations

import argparse
import json

from robot_dift.distill.manifold import DistillConfig


def _config_from_args(args: argparse.Namespace):
    from robot_dift.presets import get_preset
    from robot_dift.train.loop import TrainConfig

    preset = get_preset(args.preset)
    distill = DistillConfig(
        **{
            **preset.distill.__dict__,
            "lambda_0": args.lambda_0,
            "lambda_min": args.lambda_min,
            "decay_fraction": args.decay_fraction,
            "lambda_mode": args.lambda_mode,
            **({"maps": tuple(args.align_maps.split(","))} if args.align_maps else {}),
        }
    )
    return TrainConfig(
        stage=args.stage,
        data=tuple(args.data),
        out=args.out,
        preset=args.preset,
        encoder=args.encoder,
        resnet_width=args.resnet_width,
        sd_source=args.sd_source,
        backbone_dir=args.backbone,
        init_fpn_from_backbone=not args.fresh_fpn,
        cameras=tuple(args.cameras.split(",")) if args.cameras else None,
        image_size=args.size,
        use_state=args.state,
        steps=args.steps,
        batch_size=args.batch_size,
        grad_accum=args.grad_accum,
        lr=args.lr,
        lr_end_factor=args.lr_end_factor,
        grad_clip=args.grad_clip,
        mixed_precision=args.mixed_precision,
        seed=args.seed,
        log_every=args.log_every,
        save_every=args.save_every,
        feature_cache=not args.no_feature_cache,
        cache_dir=args.cache_dir,
        time_budget_s=args.time_budget,
        num_inference_steps=args.ddim_steps,
        noise_samples_per_obs=args.noise_samples,
        fpn_maps=tuple(args.fpn_maps.split(",")) if args.fpn_maps else None,
        readout_rope=args.readout_rope,
        distill=distill,
        tracker=args.tracker,
        num_threads=args.threads,
    )


def run(args: argparse.Namespace) -> int:
    from robot_dift.train.loop import train

    summary = train(_config_from_args(args), resume=args.resume, progress=not args.quiet)
    print(json.dumps(summary, indent=2))
    return 0


def register_cli(subparsers) -> None:
    p = subparsers.add_parser(
        "train",
        help=__doc__.splitlines()[0],
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "stage", choices=["stage1", "stage2"], help="stage1: Student + alignment; stage2: frozen Student"
    )
    p.add_argument(
        "--data",
        action="append",
        required=True,
        metavar="PATH",
        help="robomimic HDF5 file or LeRobot v3 folder (repeat for several)",
    )
    p.add_argument("--out", required=True, help="run folder (checkpoints, logs, exports)")
    p.add_argument("--preset", default="tiny", choices=["tiny", "paper"], help="model preset (default tiny)")
    p.add_argument(
        "--encoder",
        default="robot_dift",
        choices=["robot_dift", "dp_resnet"],
        help="robot_dift, or dp_resnet (Diffusion Policy's ResNet-18-GN, stage2 only)",
    )
    p.add_argument("--resnet-width", type=int, default=64, help="dp_resnet base width (64 = ResNet-18)")
    p.add_argument(
        "--sd-source",
        help="stage1: hub id or diffusers folder of the Teacher (e.g. a pretrained tiny "
        "teacher, or local SD2.1); default: the preset's",
    )
    p.add_argument("--backbone", help="stage2: exported Robot-DIFT backbone folder (frozen)")
    p.add_argument(
        "--fresh-fpn", action="store_true", help="stage2: do not initialise S2-FPN from the backbone"
    )
    p.add_argument("--cameras", help="comma-separated camera names (default: the dataset's)")
    p.add_argument("--size", type=int, help="image size fed to the backbone (default: the preset's)")
    p.add_argument("--state", action="store_true", help="add proprioception (off in the paper's preset)")
    p.add_argument("--steps", type=int, default=1000, help="optimiser steps T (default 1000)")
    p.add_argument("--batch-size", type=int, default=32, help="effective global batch (paper: 256)")
    p.add_argument(
        "--grad-accum", type=int, default=1, help="gradient accumulation steps (keeps the global batch)"
    )
    p.add_argument("--lr", type=float, default=1e-4, help="Adam learning rate (paper 1e-4)")
    p.add_argument("--lr-end-factor", type=float, default=0.1, help="linear LR decay to lr x this at step T")
    p.add_argument("--grad-clip", type=float, default=1.0, help="gradient norm clip (default 1.0)")
    p.add_argument(
        "--mixed-precision", default="no", choices=["no", "bf16"], help="bf16 autocast, fp32 weights"
    )
    p.add_argument("--lambda-0", type=float, default=0.1, help="stage1: initial alignment weight (Eq. 4)")
    p.add_argument("--lambda-min", type=float, default=0.001, help="stage1: final alignment weight")
    p.add_argument("--decay-fraction", type=float, default=0.5, help="stage1: T_decay = floor(fraction x T)")
    p.add_argument(
        "--lambda-mode",
        default="anneal",
        choices=["anneal", "constant"],
        help="constant = the NoAnneal ablation",
    )
    p.add_argument(
        "--align-maps", help="stage1: comma-separated aligned maps (default all 11: mid,us1..us10)"
    )
    p.add_argument("--ddim-steps", type=int, help="DDIM inference steps of the exported policy")
    p.add_argument("--noise-samples", type=int, default=1, help="noise draws per observation encoding")
    p.add_argument(
        "--fpn-maps",
        help="comma-separated S2-FPN input maps, coarse to fine (default: the preset's us3,us6,us8)",
    )
    p.add_argument(
        "--readout-rope",
        choices=["keys", "keys_values", "none"],
        help="2D RoPE in the readout: keys (authors', default), keys_values, none",
    )
    p.add_argument(
        "--no-feature-cache",
        action="store_true",
        help="recompute frozen parts every step instead of caching VAE latents (stage1) / Student maps (stage2)",
    )
    p.add_argument("--cache-dir", help="feature cache folder (default <out>/cache)")
    p.add_argument("--time-budget", type=float, help="stop after this many seconds (checkpoint + export)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--threads", type=int, help="torch intra-op threads (1 is fastest when jobs share the cores)"
    )
    p.add_argument("--log-every", type=int, default=10)
    p.add_argument("--save-every", type=int, default=500, help="checkpoint every N steps")
    p.add_argument("--tracker", default="tensorboard", choices=["tensorboard", "none"])
    p.add_argument("--resume", action="store_true", help="continue from the latest checkpoint in --out")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=run)
