"""`robot-dift train vla`: OpenVLA's architecture with any registry encoder as its vision tower.

    robot-dift train vla --tower openvla --data demos.hdf5 --out runs/vla                 # tiny, LoRA
    robot-dift train vla --tower robot-dift@runs/stage1/backbone_ema --data demos.hdf5 --out runs/dift-vla
    robot-dift train vla --tower dinov2@runs/dino:L10 --tower siglip:L1 --data d.hdf5 --out runs/ds-vla
    robot-dift train vla --preset paper --tower openvla --openvla /models/openvla-7b \\
        --data libero.hdf5 --out runs/openvla-ft                                          # OpenVLA's checkpoint
    robot-dift train vla --preset paper --tower robot-dift@runs/stage1/backbone_ema \\
        --openvla /models/openvla-7b --data libero.hdf5 --out runs/dift-vla              # DIFT-VLA

--tower: "openvla" (OpenVLA's fused DINOv2-reg + SigLIP tower) or registry parts
"encoder[@source][:map]", concatenated by channel; a Stage I export's map defaults to its S2-FPN.
--openvla: start from OpenVLA's published checkpoint (HF layout, openvla/openvla-7b): its LLM, and
its tower + projector when the tower is its own; with another tower the projector starts fresh.
The policy is exported to <out>/policy; `robot-dift eval --policy <out>/policy` and
`robot-dift serve --policy <out>/policy` load it with no extra flags. docs/vla.md.
"""

from __future__ import annotations

import argparse
import json

from robot_dift.vla.config import MODES

FLAG_PATHS = {
    "steps": "run.steps",
    "batch_size": "optim.batch_size",
    "grad_accum": "optim.grad_accum",
    "lr": "optim.lr",
    "seed": "run.seed",
    "threads": "run.num_threads",
    "log_every": "run.log_every",
    "save_every": "run.save_every",
    "tracker": "run.tracker",
    "time_budget": "run.time_budget_s",
}


def config_from_args(args: argparse.Namespace):
    from robot_dift.config import apply_overrides, load_config  # lazy: keeps --help instant
    from robot_dift.data import open_dataset
    from robot_dift.train.config import DataConfig, OptimConfig
    from robot_dift.train.runner import RunConfig
    from robot_dift.vla.presets import resolve_vla
    from robot_dift.vla.train import VLATrainConfig

    overrides = {
        path: getattr(args, flag) for flag, path in FLAG_PATHS.items() if getattr(args, flag) is not None
    }
    for item in args.set or ():
        key, sep, value = item.partition("=")
        if not sep:
            raise ValueError(f"--set {item!r}: expected PATH=VALUE")
        try:
            overrides[key] = json.loads(value)
        except json.JSONDecodeError:
            overrides[key] = value
    if args.config:
        cfg = load_config(VLATrainConfig, args.config)
        if args.out:
            overrides["run.out"] = args.out
        return apply_overrides(cfg, overrides)
    if not args.data or not args.out or not args.tower:
        raise ValueError("give --tower, --data and --out (or --config FILE)")
    reader = open_dataset(args.data[0])
    fields = {
        "action_dim": args.action_dim if args.action_dim is not None else reader.action_dim,
        "camera": args.camera or reader.camera_keys[0],
        "mode": args.mode,
    }
    if args.lora_rank is not None:
        fields["lora_rank"] = args.lora_rank
    if args.train_tower:
        fields["train_tower"] = True
    if args.size is not None:
        fields["image_size"] = args.size
    vla = resolve_vla(args.preset, args.tower, llm_source=args.llm_source, grid=args.grid, **fields)
    optim = OptimConfig(batch_size=16, lr=5e-4, lr_end_factor=1.0)
    cfg = VLATrainConfig(
        vla=vla,
        data=DataConfig(paths=tuple(args.data)),
        run=RunConfig(out=args.out, steps=300),
        optim=optim,
        openvla_source=args.openvla,
    )
    return apply_overrides(cfg, overrides)


def run(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    if args.print_config:
        print(json.dumps(cfg.to_dict(), indent=2))
        return 0
    from robot_dift.vla.train import train_vla  # lazy: the training stack

    print(json.dumps(train_vla(cfg, resume=args.resume, progress=not args.quiet), indent=2))
    return 0


def register_cli(subparsers) -> None:
    p = subparsers.add_parser(
        "train",
        help=__doc__.splitlines()[0],
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "stage", choices=["vla"], help="vla: fine-tune the VLA (stage1 / stage2: robot-dift train --help)"
    )
    p.add_argument(
        "--config", help="a saved VLATrainConfig (<out>/train_config.json); options given override it"
    )
    p.add_argument(
        "--data", action="append", metavar="PATH", help="robomimic HDF5 or LeRobot v3 folder (repeat)"
    )
    p.add_argument("--out", help="run folder (checkpoints, logs, <out>/policy)")
    p.add_argument(
        "--preset", default="tiny", choices=["tiny", "paper"], help="tiny (CPU widths) or paper (7B)"
    )
    p.add_argument(
        "--tower",
        action="append",
        metavar="SPEC",
        help="'openvla', or a registry part 'encoder[@source][:map]' (repeat: concatenated by channel)",
    )
    p.add_argument("--grid", type=int, help="average-pool every tower part's map to GRID x GRID tokens")
    p.add_argument(
        "--mode", default="lora", choices=list(MODES), help="what trains besides the projector (default lora)"
    )
    p.add_argument("--train-tower", action="store_true", help="mode full: also fine-tune OpenVLA's own tower")
    p.add_argument("--lora-rank", type=int, help="LoRA rank r (alpha = min(r, 16); OpenVLA: 32)")
    p.add_argument("--llm-source", help="Llama weights folder / hub id (paper: meta-llama/Llama-2-7b-hf)")
    p.add_argument(
        "--openvla", help="OpenVLA checkpoint folder / hub id (HF layout, e.g. openvla/openvla-7b)"
    )
    p.add_argument("--action-dim", type=int, help="action dimension (default: the data's; must match it)")
    p.add_argument("--camera", help="the one camera the VLA reads (default: the data's first)")
    p.add_argument("--size", type=int, help="frame size given to the policy")
    p.add_argument("--steps", type=int, help="optimiser steps (default 300)")
    p.add_argument("--batch-size", type=int, help="global batch (default 16)")
    p.add_argument("--grad-accum", type=int)
    p.add_argument(
        "--lr", type=float, help="AdamW learning rate (default 5e-4, constant: OpenVLA's LoRA recipe)"
    )
    p.add_argument("--seed", type=int)
    p.add_argument("--threads", type=int, help="torch intra-op threads")
    p.add_argument("--log-every", type=int)
    p.add_argument("--save-every", type=int)
    p.add_argument("--tracker", choices=["tensorboard", "none"])
    p.add_argument("--time-budget", type=float, help="stop after this many seconds of training")
    p.add_argument(
        "--set", action="append", metavar="PATH=VALUE", help="any config field, e.g. vla.lora_dropout=0.1"
    )
    p.add_argument("--resume", action="store_true", help="continue from the latest checkpoint in --out")
    p.add_argument("--print-config", action="store_true", help="print the resolved config and exit")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=run)
