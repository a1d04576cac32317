"""What the latent-diffusion encoders share (Robot-DIFT's Student, raw DIFT, the clean Teacher).

Input stage: the frozen VAE's posterior mode times its scaling factor, z0 = E(x) (docs/facts.md
section 2) - deterministic and the costliest part on a CPU, so `inputs_cacheable`. The captions
go through the diffusion model's own frozen text encoder (cached per caption). The export folder
is a complete diffusers layout (unet/ vae/ text_encoder/ tokenizer/ scheduler/), loadable by
`load_sd_components` like SD2.1 itself.

The input stage can be the fast TAESD-style encoder instead of the VAE (`latent_encoder`, e.g.
Robot-DIFT's `latent_encoder="tiny"`): same z0 units, ~10x cheaper; the SD VAE is still kept (in
`vae/`, so the folder stays a complete diffusers layout) and gives the Teacher its latents when
asked (`teacher_latents`).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import torch

from robot_dift.backbone.latents import LatentEncoder, TinyLatentEncoder
from robot_dift.backbone.sd import SDComponents, load_sd_components
from robot_dift.backbone.text import CachedTextEncoder
from robot_dift.encoders.base import Encoder, check_images_unit
from robot_dift.hub import resolve_source

PAPER_IMAGE_SIZE = 256  # the paper's 256 x 256 frames (32 x 32 latents), whatever the VAE was trained at


def default_input_size(config, components: SDComponents) -> int:
    """`config.input_size`, else the VAE's training resolution capped at the paper's 256 px."""
    if config.input_size is not None:
        return int(config.input_size)
    return min(int(components.vae.config.sample_size), PAPER_IMAGE_SIZE)


class LatentDiffusionEncoder(Encoder):
    """VAE latents + cached caption embeddings; subclasses run the U-Net."""

    inputs_cacheable = True

    def __init__(
        self,
        components: SDComponents,
        input_size: int,
        text_conditioning: bool = True,
        latent_encoder: TinyLatentEncoder | None = None,
    ):
        super().__init__()
        if latent_encoder is None:
            self.latents = LatentEncoder(components.vae)  # what makes z0: the SD VAE
        else:
            self.latents = latent_encoder  # what makes z0: the fast encoder
            self.sd_vae_latents = LatentEncoder(components.vae)  # kept for the export and the Teacher
            vae = self.sd_vae_latents
            if (latent_encoder.downsample_factor, latent_encoder.latent_channels) != (
                vae.downsample_factor,
                int(vae.vae.config.latent_channels),
            ):
                raise ValueError(
                    f"the latent encoder makes {latent_encoder.latent_channels} channels at 1/"
                    f"{latent_encoder.downsample_factor}, the VAE {vae.vae.config.latent_channels} at 1/"
                    f"{vae.downsample_factor}: its latents do not fit the U-Net"
                )
        self.text = CachedTextEncoder(components.tokenizer, components.text_encoder)
        self.scheduler = components.scheduler  # kept so an export is a complete diffusers folder
        self.input_size = int(input_size)
        self.text_conditioning = text_conditioning
        f = self.latents.downsample_factor
        if self.input_size % f:
            raise ValueError(f"input_size={self.input_size} must be divisible by the VAE's factor {f}")

    @property
    def vae_latents(self) -> LatentEncoder:
        """The SD VAE's latent encoder (the one that makes z0 unless a fast encoder replaced it)."""
        return self.sd_vae_latents if isinstance(self.latents, TinyLatentEncoder) else self.latents

    @property
    def text_conditioned(self) -> bool:
        return self.text_conditioning

    @staticmethod
    def load_components(source: str, torch_dtype: torch.dtype | None = None) -> SDComponents:
        """SD components from a hub id or a diffusers folder (SD2.1, the tiny teacher, an export)."""
        path = resolve_source(source, "latent-diffusion components")
        return load_sd_components(path, torch_dtype)

    def encode_inputs(self, images: torch.Tensor) -> torch.Tensor:
        """(N, 3, S, S) float [0, 1] -> z0 (N, c, S/f, S/f), no grad (the VAE is frozen)."""
        check_images_unit(images)
        return self.latents(images, "0_1")

    def input_fingerprint_module(self):
        return self.latents  # the latent encoder alone decides z0

    def text_embeddings(self, texts: Sequence[str] | None, n: int) -> torch.Tensor:
        """(n, L, D) U-Net conditioning: the captions (cached), or the empty prompt."""
        if texts is None or not self.text_conditioning:
            texts = [""] * n
        if len(texts) != n:
            raise ValueError(f"got {len(texts)} texts for {n} images; give one per image")
        return self.text(list(texts))

    def deployed_latents(self) -> torch.nn.Module:
        return self.latents

    def compile_for_inference(self, mode: str) -> None:
        """The U-Net as one module, and the latent encoder's convolutional encoder on its own."""
        super().compile_for_inference(mode)
        self.latents.vae.encoder.compile(mode=mode)

    def components(self, unet) -> SDComponents:
        return SDComponents(
            unet, self.vae_latents.vae, self.text.text_model, self.text.tokenizer, self.scheduler
        )

    def save_components(self, path: Path, unet) -> None:
        self.components(unet).save_pretrained(path)
