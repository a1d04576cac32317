"""`robot-dift extract`: named Student feature maps of images, saved as safetensors.

    robot-dift extract img1.png img2.jpg --prompt "press the button" --maps us3,us6,us8 --out feats.safetensors

Each image is one batch entry; the file holds one (N, C, H, W) float32 tensor per requested map
(any of mid, us1 ... us10), plus the image paths and settings in its metadata. The same inputs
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

from robot_dift.constants import UNET_MAP_NAMES


def load_images(paths: list[str], size: int) -> torch.Tensor:
    """PNG/JPEG files -> (N, 3, size, size) uint8 (RGB, bilinear resize with antialiasing)."""
    from PIL import Image, UnidentifiedImageError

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
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            f.write(len(text).to_bytes(8, "little") + text + blob[8 + n :])
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def parse_maps(text: str) -> tuple[str, ...]:
    maps = tuple(m.strip() for m in text.split(",") if m.strip())
    bad = [m for m in maps if m not in UNET_MAP_NAMES]
    if bad or not maps:
        raise argparse.ArgumentTypeError(
            f"unknown map(s) {bad or text!r}; choose from {', '.join(UNET_MAP_NAMES)}"
        )
    return maps


def run(args: argparse.Namespace) -> int:
    from robot_dift.backbone.robot_dift import RobotDiftBackbone
    from robot_dift.presets import get_preset, resolve_sd_source

    t0 = time.perf_counter()
    if args.backbone:
        backbone, _, _ = RobotDiftBackbone.from_pretrained(args.backbone)
        source = args.backbone
        default_size = 256
    else:
        preset = get_preset(args.preset)
        source = resolve_sd_source(preset)
        backbone = RobotDiftBackbone.from_source(source)
        default_size = preset.image_size
    size = args.size or default_size
    backbone.eval()
    images = load_images(args.images, size)  # (N, 3, S, S) uint8
    with torch.inference_mode():
        feats = backbone(images, [args.prompt] * len(images), maps=args.maps, input_range="uint8")
    out = Path(args.out)
    meta = {
        "images": json.dumps(args.images),
        "prompt": args.prompt,
        "source": str(source),
        "size": str(size),
        "maps": ",".join(args.maps),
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
        "--prompt", default="", help="caption conditioning the Student U-Net (default: empty prompt)"
    )
    src = p.add_mutually_exclusive_group()
    src.add_argument(
        "--preset",
        default="tiny",
        choices=["tiny", "paper"],
        help="fresh Student from the preset's diffusion model (paper = SD2.1 via from_pretrained)",
    )
    src.add_argument(
        "--backbone", metavar="DIR", help="an exported Robot-DIFT backbone folder (Stage I output)"
    )
    p.add_argument(
        "--maps",
        type=parse_maps,
        default=("us3", "us6", "us8"),
        help=f"comma-separated maps from {', '.join(UNET_MAP_NAMES)} (default us3,us6,us8)",
    )
    p.add_argument(
        "--size",
        type=int,
        default=None,
        help="square resize in pixels (default: the preset's, 256 for paper and --backbone, 64 for tiny)",
    )
    p.add_argument("--out", required=True, help="output .safetensors file (one tensor per map)")
    p.set_defaults(func=run)
