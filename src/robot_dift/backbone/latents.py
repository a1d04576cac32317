"""VAE latents z0 = E(x): posterior mode times the scaling factor (deterministic, FACTS.md section 2)."""

from __future__ import annotations

from typing import Literal

import torch
from diffusers import AutoencoderKL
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
