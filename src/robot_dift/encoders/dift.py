"""`dift` and `dift-clean`: the diffusion U-Net used directly as a feature extractor, no Stage I.

`dift` is raw DIFT (Tang et al. 2023): the SD U-Net fed the *noised* latent
z_t = sqrt(abar_t) z0 + sqrt(1 - abar_t) eps at t = 261, its decoder maps averaged over an
ensemble of n noise draws (n = 1: one pass; n = 8: the DIFT paper), all draws in one batched pass.
The noise makes it stochastic; it comes in as an argument (`noise_shape`), so training keys it
per sample and evaluation per episode.

`dift-clean` is the Teacher on the *clean* latent z0 at the same t, with no Stage I: exactly the
Robot-DIFT Student before any training. Against `robot-dift` it separates what clean input buys
from what distillation buys; against `dift`, what the noise costs.

Both share the VAE stage with Robot-DIFT (posterior mode; the DIFT reference code samples the
posterior - sharing it keeps the swap controlled) and condition on the caption through SD's own
text encoder unless `text_conditioning` is off.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
from einops import rearrange

from robot_dift.backbone.sd import SDComponents
from robot_dift.backbone.unet_maps import UNetFeatureExtractor, validate_map_names
from robot_dift.constants import DEFAULT_FPN_MAPS, UNET_MAP_NAMES
from robot_dift.encoders.base import EncoderConfig, EncoderOutput
from robot_dift.encoders.latent_diffusion import LatentDiffusionEncoder, default_input_size


@dataclass(frozen=True)
class DiftConfig(EncoderConfig):
    NAMES = ("dift", "dift-clean")

    name: str = "dift"
    timestep: int = 261  # t of the DIFT paper for SD2.1 semantic correspondence
    ensemble_size: int = 1  # n noise draws averaged (the DIFT paper uses 8); dift-clean: 1
    text_conditioning: bool = True
    early_stop: bool = True

    def __post_init__(self):
        super().__post_init__()
        if self.maps is not None:
            validate_map_names(self.maps)
        if self.ensemble_size < 1:
            raise ValueError(f"ensemble_size={self.ensemble_size} must be >= 1")
        if self.name == "dift-clean" and self.ensemble_size != 1:
            raise ValueError(
                f"dift-clean has no noise to average; ensemble_size={self.ensemble_size} must be 1"
            )
        if self.timestep < 0:
            raise ValueError(f"timestep={self.timestep} must be >= 0")


class DiftEncoder(LatentDiffusionEncoder):
    default_maps = DEFAULT_FPN_MAPS
    native_map = "us6"  # DIFT's choice (up_ft_index 1), Table 2b's single-layer DIFT row

    def __init__(self, components: SDComponents, config: DiftConfig, input_size: int):
        super().__init__(components, input_size, config.text_conditioning)
        self.config = config
        n_train = int(components.scheduler.config.num_train_timesteps)
        if config.timestep >= n_train:
            raise ValueError(f"timestep={config.timestep} must be < the scheduler's {n_train} train steps")
        self.extractor = UNetFeatureExtractor(components.unet.eval(), early_stop=config.early_stop)
        self.extractor.requires_grad_(False)

    @classmethod
    def build(cls, config: DiftConfig, torch_dtype: torch.dtype | None = None) -> DiftEncoder:
        if config.source is None:
            raise ValueError(
                f"{config.name} needs a source: SD2.1 (hub id or folder) or the tiny teacher folder"
            )
        components = cls.load_components(config.source, torch_dtype)
        return cls(components, config, default_input_size(config, components))

    @property
    def noised(self) -> bool:
        return self.config.name == "dift"

    @property
    def stochastic(self) -> bool:
        return self.noised

    @property
    def unet(self):
        return self.extractor.unet

    def map_channels(self) -> dict[str, int]:
        channels = self.extractor.map_channels()
        return {m: channels[m] for m in UNET_MAP_NAMES if m in channels}

    def noise_shape(self, inputs: torch.Tensor) -> tuple[int, ...] | None:
        """(N, n, c, h, w): n draws of eps per image."""
        if not self.noised:
            return None
        return self.ensemble_noise_shape(inputs, self.config.ensemble_size)

    def forward_inputs(
        self,
        inputs: torch.Tensor,
        texts: Sequence[str] | None = None,
        maps: Sequence[str] | None = None,
        noise: torch.Tensor | None = None,
    ) -> EncoderOutput:
        maps = self.check_maps(maps or self.maps)
        z0 = inputs  # (N, c, h, w)
        b, n = z0.shape[0], self.config.ensemble_size
        text_emb = self.text_embeddings(texts, b).to(z0.device, z0.dtype)  # (N, L, D)
        t = torch.full((b * n,), self.config.timestep, device=z0.device, dtype=torch.long)
        if self.noised:
            eps = self.flat_noise(z0, noise)  # (N n, c, h, w)
            z = self.scheduler.add_noise(
                z0.repeat_interleave(n, 0), eps, t
            )  # sqrt(abar_t) z0 + sqrt(1-abar_t) eps
            text_emb = text_emb.repeat_interleave(n, 0)
        else:
            z = z0  # dift-clean: the Teacher on the clean latent
        with torch.no_grad():
            out = self.extractor(z, t, text_emb, maps)  # {name: (N n, C, H, W)}
        out = {k: rearrange(v, "(b n) c h w -> b n c h w", n=n).mean(1) for k, v in out.items()}
        return EncoderOutput(out, inputs=z0, context=text_emb[::n] if n > 1 else text_emb)

    def save_weights(self, path: Path) -> None:
        self.save_components(path, self.extractor.unet)
