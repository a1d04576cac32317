"""Clean latents z0 = E(x) for the U-Net, from the SD VAE or from a fast TAESD-style encoder.

- `LatentEncoder`: the SD VAE's posterior mode times its scaling factor (deterministic, docs/facts.md
  section 2): z0 = mode(q(z | x)) * 0.18215 for SD2.1.
- `TinyLatentEncoder`: diffusers' `AutoencoderTiny` encoder (TAESD: ~1.2M parameters against the VAE
  encoder's ~34M, ~10x less CPU time; docs/facts.md section 6), which maps x in [-1, 1] straight to
  SD-scaled latents. Its convention, the one diffusers' pipelines apply to any autoencoder:
  z0 = encode(x).latents * config.scaling_factor, where an SD-latent TAESD has scaling_factor 1.0
  (its output is already in the U-Net's units: TAESD regresses mode * 0.18215). The project's own
  (`robot-dift distill-latent-encoder`) is trained to that target and saved with scaling_factor 1.0,
  so a `madebyollin/taesd` folder and a distilled one load and behave the same way.

Paper symbol -> code: x -> `images`, E -> `LatentEncoder` / `TinyLatentEncoder`, z0 -> the output.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Literal

import torch
from diffusers import AutoencoderKL, AutoencoderTiny
from torch import nn

ImageRange = Literal["uint8", "0_1", "-1_1"]
IMAGE_RANGES: tuple[str, ...] = ("uint8", "0_1", "-1_1")
_TOL = 1e-3


def to_signed_unit(images: torch.Tensor, input_range: ImageRange) -> torch.Tensor:
    """Convert (N, 3, H, W) images in the declared range to float [-1, 1] (the VAE's input range).

    The range is explicit: uint8 tensors must be declared "uint8", floats "0_1" or "-1_1". Values
    outside the declared range raise, naming the observed min/max, rather than being clipped.
    """
    if input_range not in IMAGE_RANGES:
        raise ValueError(f"input_range={input_range!r}; allowed: {IMAGE_RANGES}")
    if images.ndim != 4 or images.shape[1] != 3:
        raise ValueError(f"images must be (N, 3, H, W); got shape {tuple(images.shape)}")
    if input_range == "uint8":
        if images.dtype != torch.uint8:
            raise ValueError(f"input_range='uint8' needs a torch.uint8 tensor; got {images.dtype}")
        return images.float().div(127.5).sub(1.0)
    if not images.is_floating_point():
        raise ValueError(
            f"input_range={input_range!r} needs a floating tensor; got {images.dtype} "
            "(declare input_range='uint8' for uint8 images)"
        )
    lo, hi = (0.0, 1.0) if input_range == "0_1" else (-1.0, 1.0)
    if images.device.type == "meta":  # no data to check (shape-only runs)
        return images * 2.0 - 1.0 if input_range == "0_1" else images
    mn, mx = float(images.min()), float(images.max())
    if mn < lo - _TOL or mx > hi + _TOL or images.isnan().any():
        raise ValueError(
            f"images declared {input_range!r} must lie in [{lo}, {hi}]; got min={mn:.4g}, "
            f"max={mx:.4g}{' (with NaN)' if images.isnan().any() else ''}"
        )
    return images * 2.0 - 1.0 if input_range == "0_1" else images


class LatentEncoder(nn.Module):
    """Frozen VAE encoder: images -> z0 = mode(q(z | x)) * scaling_factor, (N, c, H/f, W/f)."""

    def __init__(self, vae: AutoencoderKL):
        super().__init__()
        self.vae = vae.requires_grad_(False).eval()
        self.scaling_factor = float(vae.config.scaling_factor)

    def train(self, mode: bool = True):  # frozen by construction
        return super().train(False)

    @property
    def downsample_factor(self) -> int:
        return 2 ** (len(self.vae.config.block_out_channels) - 1)

    @torch.no_grad()
    def forward(self, images: torch.Tensor, input_range: ImageRange = "0_1") -> torch.Tensor:
        x = to_signed_unit(images, input_range).to(self.vae.dtype)  # (N, 3, H, W) in [-1, 1]
        f = self.downsample_factor
        if x.shape[-1] % f or x.shape[-2] % f:
            raise ValueError(f"image size {tuple(x.shape[-2:])} must be divisible by the VAE factor {f}")
        posterior = self.vae.encode(x).latent_dist
        return posterior.mode() * self.scaling_factor  # (N, c, H/f, W/f)


# ---------------------------------------------------------------------------------------------
# The fast latent encoder (TAESD architecture)

LATENT_ENCODER_DIR = "latent_encoder"  # the tiny encoder's folder inside an export / a distillation run
LATENT_ENCODER_RECORD = "latent_encoder.json"  # what a distilled folder records (target VAE, metrics)
TAESD_BLOCKS = (1, 3, 3, 3)  # AutoencoderTiny's default encoder: blocks per level (stride 2 from level 1)
TAESD_WIDTH = 64


def tiny_autoencoder_config(
    downsample_factor: int = 8, latent_channels: int = 4, width: int = TAESD_WIDTH
) -> dict:
    """AutoencoderTiny config of TAESD's design for a VAE of `downsample_factor` (8 for SD2.1: the
    default (1, 3, 3, 3) blocks; 4 for the tiny preset's VAE: (1, 3, 3)), scaling_factor 1.0."""
    levels = int(downsample_factor).bit_length()  # 8 -> 4 levels, 4 -> 3
    if downsample_factor < 1 or 2 ** (levels - 1) != downsample_factor or levels > len(TAESD_BLOCKS):
        raise ValueError(f"downsample_factor={downsample_factor} must be 1, 2, 4 or 8")
    blocks = TAESD_BLOCKS[:levels]
    return dict(
        encoder_block_out_channels=(width,) * levels,
        decoder_block_out_channels=(width,) * levels,
        num_encoder_blocks=blocks,
        num_decoder_blocks=tuple(reversed(blocks)),
        latent_channels=latent_channels,
        scaling_factor=1.0,
    )


def tiny_autoencoder_for(vae: AutoencoderKL, width: int = TAESD_WIDTH, seed: int = 0) -> AutoencoderTiny:
    """A random-weight AutoencoderTiny whose encoder matches `vae`'s latent shape (same factor, channels)."""
    factor = 2 ** (len(vae.config.block_out_channels) - 1)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return AutoencoderTiny(**tiny_autoencoder_config(factor, int(vae.config.latent_channels), width))


def tiny_latents(autoencoder: AutoencoderTiny, x: torch.Tensor) -> torch.Tensor:
    """x (N, 3, H, W) in [-1, 1] -> z0 = encode(x).latents * scaling_factor (N, c, H/f, W/f), with grad."""
    return autoencoder.encoder(x) * float(autoencoder.config.scaling_factor)


def tiny_autoencoder_folder(path: str | os.PathLike) -> Path:
    """The AutoencoderTiny folder in `path`: `path` itself (a TAESD / diffusers AutoencoderTiny folder with
    config.json) or its `latent_encoder/` (a distillation run, a Robot-DIFT export). Raises naming both."""
    path = Path(path).expanduser()
    for folder in (path, path / LATENT_ENCODER_DIR):
        config = folder / "config.json"
        if config.is_file():
            name = json.loads(config.read_text()).get("_class_name")
            if name not in (None, "AutoencoderTiny"):
                raise ValueError(f"{config}: a {name} folder, not an AutoencoderTiny (TAESD) one")
            return folder
    raise FileNotFoundError(
        f"no tiny latent encoder in {str(path)!r}: expected an AutoencoderTiny folder (config.json + "
        f"diffusion_pytorch_model.safetensors, the madebyollin/taesd layout) there or in its "
        f"{LATENT_ENCODER_DIR}/ (written by `robot-dift distill-latent-encoder --out DIR`)"
    )


def load_tiny_autoencoder(path: str | os.PathLike, torch_dtype: torch.dtype | None = None) -> AutoencoderTiny:
    folder = tiny_autoencoder_folder(path)
    kwargs = {"torch_dtype": torch_dtype} if torch_dtype is not None else {}
    return AutoencoderTiny.from_pretrained(folder, **kwargs)


class TinyLatentEncoder(nn.Module):
    """Frozen TAESD-style encoder: images -> z0 = encode(x).latents * scaling_factor, (N, c, H/f, W/f).

    A drop-in for `LatentEncoder` (same call, same output units); `vae` is the AutoencoderTiny (its
    decoder is kept so the folder round-trips, and never runs here)."""

    def __init__(self, autoencoder: AutoencoderTiny):
        super().__init__()
        self.vae = autoencoder.requires_grad_(False).eval()
        self.scaling_factor = float(autoencoder.config.scaling_factor)

    def train(self, mode: bool = True):  # frozen by construction
        return super().train(False)

    @property
    def downsample_factor(self) -> int:
        return 2 ** (len(self.vae.config.num_encoder_blocks) - 1)

    @property
    def latent_channels(self) -> int:
        return int(self.vae.config.latent_channels)

    @torch.no_grad()
    def forward(self, images: torch.Tensor, input_range: ImageRange = "0_1") -> torch.Tensor:
        x = to_signed_unit(images, input_range).to(self.vae.dtype)  # (N, 3, H, W) in [-1, 1]
        f = self.downsample_factor
        if x.shape[-1] % f or x.shape[-2] % f:
            raise ValueError(f"image size {tuple(x.shape[-2:])} must be divisible by the encoder factor {f}")
        # channels-last activations: oneDNN's bf16 convolutions at 256 px ran 4.5x faster with them here
        # (2 frames, 1 thread: 499 -> 111 ms; fp32 596 -> 535 ms); z0 is handed on in the default layout
        x = x.contiguous(memory_format=torch.channels_last)
        return tiny_latents(self.vae, x).contiguous()  # (N, c, H/f, W/f)
