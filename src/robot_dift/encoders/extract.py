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

import numpy as np
import torch
from safetensors.torch import save as safetensors_bytes

from robot_dift.encoders import ENCODERS, build_encoder, load_encoder
from robot_dift.io_utils import write_bytes_atomic
from robot_dift.presets import PRESETS, resolve_encoder


def load_images(paths: list[str], size: int) -> torch.Tensor:
    """PNG/JPEG files -> (N, 3, size, size) uint8 (RGB, bilinear resize with antialiasing)."""
    from PIL import Image, UnidentifiedImageError  # lazy: heavy dependency (Pillow)

    out = []
    for p in paths:
        if not os.path.isfile(p):
            raise FileNotFoundError(f"image {p!r} does not exist")
        try:
            with Image.open(p) as im:
                im = im.convert("RGB").resize((size, size), Image.BILINEAR)
                out.append(torch.from_numpy(np.asarray(im).copy()).permute(2, 0, 1))
        except UnidentifiedImageError as err:
            raise ValueError(f"{p!r} is not a readable image (PNG/JPEG expected)") from err
    return torch.stack(out)


def save_safetensors_canonical(
    tensors: dict[str, torch.Tensor], path: str | os.PathLike, metadata: dict[str, str]
) -> None:
    """Write a safetensors file whose bytes depend only on the tensors and the metadata, atomically.

    safetensors' writer emits `__metadata__` in hash-map order, which changes from run to run, so
    two runs on the same input give files with different bytes. The header JSON is rewritten here
    with sorted keys (tensor names and metadata keys) and padded with spaces to a multiple of 8
    bytes as safetensors pads it; data offsets count from the end of the header, so the data block
    is kept as it is.
    """
    blob = safetensors_bytes({k: tensors[k] for k in sorted(tensors)}, metadata=metadata)
    n = int.from_bytes(blob[:8], "little")
    header = json.loads(blob[8 : 8 + n])
    text = json.dumps(header, sort_keys=True, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 8)
    write_bytes_atomic(path, len(text).to_bytes(8, "little") + text + blob[8 + n :])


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
        default="robot-dift",
        choices=list(ENCODERS),
        help="registry encoder (default robot-dift)",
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
