"""`robot-dift extract`: named feature maps of images from any registry encoder, saved as safetensors.

    robot-dift extract img1.png img2.jpg --prompt "press the button" --maps us3,us6,us8 --out feats.safetensors
    robot-dift extract frame.png --backbone runs/stage1/backbone_ema --out f.safetensors   # a Stage I export
    robot-dift extract frame.png --encoder dinov2 --preset paper --maps L2,L11 --out f.safetensors

Each image is one batch entry; the file holds one (N, C, H, W) float32 tensor per requested map
(the encoder's names: mid, us1 ... us10 for the U-Nets, L<i> for ViTs ...), plus the image paths
and settings in its metadata. The same inputs
give a byte-identical file (the header's keys are sorted; see `save_safetensors_canonical`).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import torch

from robot_dift.encoders import DEFAULT_ENCODER, ENCODERS, build_encoder, load_encoder
from robot_dift.encoders.extract import load_images, save_safetensors_canonical
from robot_dift.presets import PRESETS, resolve_encoder


def parse_maps(text: str) -> tuple[str, ...]:
    maps = tuple(m.strip() for m in text.split(",") if m.strip())
    if not maps:
        raise argparse.ArgumentTypeError(f"no map names in {text!r}; e.g. us3,us6,us8")
    return maps


def build_from_args(args: argparse.Namespace):
    """The encoder to extract with: an export folder (--backbone), else the registry entry at the preset."""

    if args.backbone:
        return load_encoder(args.backbone), args.backbone
    config = resolve_encoder(args.preset, args.encoder, args.encoder_source)
    return build_encoder(config), config.source or f"{args.encoder} (random weights, {args.preset} scale)"


def run(args: argparse.Namespace) -> int:
    t0 = time.perf_counter()
    for path in args.images:  # before any model is loaded
        if not os.path.isfile(path):
            raise FileNotFoundError(f"image {path!r} does not exist")
    encoder, source = build_from_args(args)
    encoder.eval()
    maps = encoder.check_maps(args.maps or encoder.maps)
    size = args.size or encoder.input_size  # an export records the size it was trained at
    images = load_images(args.images, size)  # (N, 3, S, S) uint8
    with torch.inference_mode():
        x = images.float().div(255.0)
        noise = None
        if encoder.stochastic:  # e.g. raw DIFT: a fixed seed makes the file reproducible
            inputs = encoder.encode_inputs(x)
            g = torch.Generator().manual_seed(args.seed)
            noise = torch.randn(encoder.noise_shape(inputs), generator=g)
        feats = encoder(x, [args.prompt] * len(images), maps=maps, noise=noise)
    out = Path(args.out)
    meta = {
        "images": json.dumps(args.images),
        "prompt": args.prompt,
        "encoder": encoder.config.name,
        "source": str(source),
        "size": str(size),
        "maps": ",".join(maps),
    }
    save_safetensors_canonical({k: v.float().contiguous() for k, v in feats.items()}, out, meta)
    print(f"{'map':<6} {'shape (N, C, H, W)':<24}")
    for k, v in feats.items():
        print(f"{k:<6} {str(tuple(v.shape)):<24}")
    print(f"wrote {out} ({len(images)} image(s) at {size} px, {time.perf_counter() - t0:.2f} s)")
    return 0


def register_cli(subparsers) -> None:
    p = subparsers.add_parser(
        "extract",
        help=__doc__.splitlines()[0],
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("images", nargs="+", help="PNG/JPEG image files; each becomes one batch entry")
    p.add_argument(
        "--prompt", default="", help="caption conditioning text-conditioned encoders (default: empty)"
    )
    p.add_argument(
        "--encoder",
        default=DEFAULT_ENCODER,
        choices=list(ENCODERS),
        help=f"registry encoder (default {DEFAULT_ENCODER})",
    )
    p.add_argument(
        "--preset",
        default="tiny",
        choices=list(PRESETS),
        help="scale of a fresh encoder (paper = SD2.1 / hub checkpoints via from_pretrained)",
    )
    p.add_argument("--encoder-source", help="the encoder's weights (hub id or folder); default: the preset's")
    p.add_argument(
        "--backbone",
        metavar="DIR",
        help="an encoder export folder (Stage I's backbone_ema, a policy's encoder/)",
    )
    p.add_argument(
        "--maps", type=parse_maps, default=None, help="comma-separated maps (default: the encoder's)"
    )
    p.add_argument(
        "--size",
        type=int,
        default=None,
        help="square resize in pixels (default: the encoder's input size, as an export records it)",
    )
    p.add_argument("--seed", type=int, default=0, help="noise seed of stochastic encoders (dift)")
    p.add_argument("--out", required=True, help="output .safetensors file (one tensor per map)")
    p.set_defaults(func=run)
