"""`robot-dift train stage1|stage2`: the two training stages (paper S5.1) on one step runner.

    robot-dift train stage1 --data demos.hdf5 --out runs/stage1                    # CPU, tiny preset
    robot-dift train stage2 --backbone runs/stage1/backbone_ema --data target.hdf5 --out runs/stage2
    robot-dift train stage2 --encoder dinov2 --encoder-source facebook/dinov2-base --data d.hdf5 --out r
    robot-dift train stage2 --encoder resnet18-gn --encoder-opt width=32 --readout native ...
    robot-dift train stage1 --config runs/stage1/train_config.json --resume        # a saved config
    accelerate launch --multi_gpu --num_processes 8 -m robot_dift.cli train stage1 --preset paper \\
        --sd-source /models/sd21 --data /data/droid_lerobot --out runs/s1          # the paper's Stage I

Every option left out takes the preset's value (`--preset paper` alone is the paper's Stage I
recipe: global batch 256, 300k steps, bf16, lr 1e-4 -> 0.1x, DROID cameras); `--config FILE` starts
from a saved, complete config instead and the options given override it. `--print-config` shows
the resolved config and exits. The resolved config is written to <out>/train_config.json and next
to every checkpoint.

Stage I ends by exporting the deployable backbone (<out>/backbone and <out>/backbone_ema: the
encoder + S2-FPN, no Teacher or projection heads); Stage II exports the EMA policy (<out>/policy)
that `robot-dift eval` and `robot-dift serve` load.
"""

from __future__ import annotations

import argparse
import json
from typing import Any

from robot_dift.config import apply_overrides, load_config
from robot_dift.distill.alignment import LAMBDA_MODES, check_lambda_mode
from robot_dift.encoders import DEFAULT_ENCODER, ENCODERS, export_config, get_spec
from robot_dift.presets import PRESETS, TrainRecipe
from robot_dift.readout.build import READOUT_KINDS
from robot_dift.train.config import TrainConfig

# CLI option -> dotted TrainConfig field; None means "not given: the preset's (or the --config file's)"
FLAG_PATHS: dict[str, str] = {
    "cameras": "data.cameras",
    "steps": "run.steps",
    "batch_size": "optim.batch_size",
    "grad_accum": "optim.grad_accum",
    "lr": "optim.lr",
    "lr_end_factor": "optim.lr_end_factor",
    "grad_clip": "optim.grad_clip",
    "mixed_precision": "optim.mixed_precision",
    "lambda_0": "distill.lambda_0",
    "lambda_min": "distill.lambda_min",
    "decay_fraction": "distill.decay_fraction",
    "lambda_mode": "distill.lambda_mode",
    "align_maps": "distill.maps",
    "ddim_steps": "policy.head.num_inference_steps",
    "noise_samples": "policy.head.noise_samples_per_obs",
    "readout_rope": "policy.readout.rope",
    "cache_dir": "data.cache_dir",
    "time_budget": "run.time_budget_s",
    "seed": "run.seed",
    "threads": "run.num_threads",
    "log_every": "run.log_every",
    "save_every": "run.save_every",
    "tracker": "run.tracker",
    "state": "policy.use_state",
}
_CSV = ("cameras", "align_maps", "fpn_maps")


def _value(text: str) -> Any:
    """KEY=VALUE values: JSON when it parses (numbers, true/false, lists), else the string."""
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def _lambda_mode(text: str) -> str:
    try:
        return check_lambda_mode(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def _pairs(items: list[str] | None, flag: str) -> dict[str, Any]:
    out = {}
    for item in items or ():
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"{flag} {item!r}: expected KEY=VALUE")
        out[key] = _value(value)
    return out


def flag_overrides(args: argparse.Namespace) -> dict[str, Any]:
    """The dotted overrides the given options make (options left out make none)."""
    overrides = {}
    for flag, path in FLAG_PATHS.items():
        value = getattr(args, flag, None)
        if value is None:
            continue
        if flag in _CSV:
            value = tuple(v for v in value.split(",") if v)
        overrides[path] = value
    if args.no_feature_cache:
        overrides["data.feature_cache"] = False
    if args.size is not None:
        overrides["policy.image_size"] = args.size
    overrides.update(_pairs(args.set, "--set"))
    return overrides


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    source = args.backbone or args.encoder_source or args.sd_source
    if args.config:
        cfg = load_config(TrainConfig, args.config)
        if cfg.stage != args.stage:
            raise ValueError(f"--config {args.config} is a {cfg.stage} config, not {args.stage}")
        overrides = flag_overrides(args)
        if args.data:
            overrides["data.paths"] = tuple(args.data)
        if args.out:
            overrides["run.out"] = args.out
        return apply_overrides(cfg, overrides)
    if not args.data or not args.out:
        raise ValueError("give --data and --out (or --config FILE)")
    encoder = args.encoder
    if encoder is None and source:
        exported = export_config(source)
        encoder = exported.name if exported is not None else None
    fields = _pairs(args.encoder_opt, "--encoder-opt")
    if args.size is not None and get_spec(encoder or DEFAULT_ENCODER).input_follows_frames:
        fields.setdefault("input_size", args.size)
    overrides = flag_overrides(args)
    stage1_only = sorted(path.split(".", 1)[1] for path in overrides if path.startswith("distill."))
    if args.stage == "stage2" and stage1_only:
        raise ValueError(f"{', '.join(stage1_only)}: alignment options of stage1; stage2 has no alignment")
    recipe = TrainRecipe(
        stage=args.stage,
        preset=args.preset,
        data=tuple(args.data),
        encoder=encoder,
        encoder_source=source,
        encoder_fields=fields,
        readout_kind=args.readout,
        fpn_maps=tuple(args.fpn_maps.split(",")) if args.fpn_maps else None,
        init_fpn_from_export=False if args.fresh_fpn else None,
        clip_text=args.clip_text,
        overrides=overrides,
    )
    return recipe.resolve(args.out)


def run(args: argparse.Namespace) -> int:
    from robot_dift.train.stages import train

    cfg = config_from_args(args)
    if args.print_config:
        print(json.dumps(cfg.to_dict(), indent=2))
        return 0
    summary = train(cfg, resume=args.resume, progress=not args.quiet)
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
        "stage", choices=["stage1", "stage2"], help="stage1: encoder + alignment; stage2: frozen encoder"
    )
    p.add_argument(
        "--config", help="a saved TrainConfig (e.g. <out>/train_config.json); options given override it"
    )
    p.add_argument(
        "--data",
        action="append",
        metavar="PATH",
        help="robomimic HDF5 file or LeRobot v3 folder (repeat for several)",
    )
    p.add_argument("--out", help="run folder (checkpoints, logs, exports)")
    p.add_argument(
        "--preset", default="tiny", choices=list(PRESETS), help="model and recipe preset (default tiny)"
    )
    p.add_argument(
        "--encoder",
        choices=list(ENCODERS),
        help="registry encoder (`robot-dift encoders`); default: the --backbone export's, else robot-dift",
    )
    p.add_argument("--encoder-source", help="the encoder's weights: hub id, folder or export folder")
    p.add_argument(
        "--sd-source", help="latent-diffusion folder or hub id (robot-dift's Teacher = Student init; dift)"
    )
    p.add_argument("--backbone", help="stage2: an exported backbone folder (Stage I's <out>/backbone_ema)")
    p.add_argument(
        "--encoder-opt",
        action="append",
        metavar="KEY=VALUE",
        help="an encoder config field, e.g. width=32 (resnet18-gn), ensemble_size=8 (dift)",
    )
    p.add_argument(
        "--readout", default="s2fpn", choices=READOUT_KINDS, help="policy-facing readout (default s2fpn)"
    )
    p.add_argument("--fpn-maps", help="comma-separated readout maps, coarse to fine (default: the encoder's)")
    p.add_argument(
        "--fresh-fpn", action="store_true", help="stage2: do not start S2-FPN from the backbone export's"
    )
    p.add_argument(
        "--clip-text", help="the readout's CLIP text tower (hub id or folder); default: the preset's"
    )
    p.add_argument("--cameras", help="comma-separated camera names (default: the dataset's)")
    p.add_argument("--size", type=int, help="frame size (and the input size of frame-sized encoders)")
    p.add_argument(
        "--state",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="proprioception (off in the paper)",
    )
    p.add_argument("--steps", type=int, help="optimiser steps T")
    p.add_argument("--batch-size", type=int, help="effective global batch (paper: 256)")
    p.add_argument("--grad-accum", type=int, help="gradient accumulation steps (keeps the global batch)")
    p.add_argument("--lr", type=float, help="Adam learning rate (paper 1e-4)")
    p.add_argument("--lr-end-factor", type=float, help="linear LR decay to lr x this at step T")
    p.add_argument("--grad-clip", type=float, help="gradient norm clip")
    p.add_argument(
        "--mixed-precision",
        choices=["auto", "no", "bf16"],
        help="bf16 autocast with fp32 weights, or no; auto (default): the preset's preference where the device "
        "computes bf16 natively (CUDA; a CPU with AVX512-BF16 or AMX), else no",
    )
    p.add_argument("--lambda-0", type=float, help="stage1: initial alignment weight (Eq. 4)")
    p.add_argument("--lambda-min", type=float, help="stage1: final alignment weight")
    p.add_argument("--decay-fraction", type=float, help="stage1: T_decay = floor(fraction x T)")
    p.add_argument(
        "--lambda-mode",
        type=_lambda_mode,
        metavar="{" + ",".join(LAMBDA_MODES) + "}",
        help="stage1: anneal (Eq. 4), constant (NoAnneal), no-align (no alignment: the Teacher never runs)",
    )
    p.add_argument("--align-maps", help="stage1: comma-separated aligned maps (default: all the encoder's)")
    p.add_argument("--ddim-steps", type=int, help="DDIM inference steps of the exported policy")
    p.add_argument("--noise-samples", type=int, help="noise draws per observation encoding")
    p.add_argument(
        "--readout-rope", choices=["keys", "keys_values", "none"], help="2D RoPE in the language readout"
    )
    p.add_argument(
        "--no-feature-cache",
        action="store_true",
        help="recompute frozen parts every step instead of caching them",
    )
    p.add_argument("--cache-dir", help="feature cache folder (default <out>/cache)")
    p.add_argument(
        "--time-budget", type=float, help="stop after this many seconds of training (checkpoint + export)"
    )
    p.add_argument("--seed", type=int)
    p.add_argument(
        "--threads", type=int, help="torch intra-op threads (1 is fastest when jobs share the cores)"
    )
    p.add_argument("--log-every", type=int)
    p.add_argument("--save-every", type=int, help="checkpoint every N steps")
    p.add_argument("--tracker", choices=["tensorboard", "none"])
    p.add_argument(
        "--set", action="append", metavar="PATH=VALUE", help="any config field, e.g. policy.head.n_groups=4"
    )
    p.add_argument("--resume", action="store_true", help="continue from the latest checkpoint in --out")
    p.add_argument("--print-config", action="store_true", help="print the resolved config and exit")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=run)
