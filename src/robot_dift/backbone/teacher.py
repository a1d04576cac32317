"""Teacher f_theta0: the frozen, noise-conditioned diffusion U-Net (paper Eq. 1).

Frozen by construction: parameters have requires_grad=False, the module stays in eval mode
whatever `train()` is called with, and the forward runs under `torch.no_grad()`, so no optimiser
can touch it and no gradient reaches it (the stop-gradient sg(.) of Eq. S4.2).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from diffusers import DDPMScheduler, UNet2DConditionModel
from torch import nn

from robot_dift.backbone.unet_maps import UNetFeatureExtractor


def sample_tau(
    n: int,
    low: int = 1,
    high: int = 999,
    device: torch.device | str = "cpu",
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """tau ~ U{low, ..., high} (inclusive), one per view per step: (n,) int64."""
    if not 0 <= low <= high:
        raise ValueError(f"need 0 <= low <= high; got low={low}, high={high}")
    return torch.randint(low, high + 1, (n,), device=device, generator=generator)


def noise_latents(
    scheduler: DDPMScheduler,
    z0: torch.Tensor,
    tau: torch.Tensor,
    generator: torch.Generator | None = None,
    noise: torch.Tensor | None = None,
) -> torch.Tensor:
    """z_tau = sqrt(abar_tau) z0 + sqrt(1 - abar_tau) eps, eps ~ N(0, I) (paper Eq. 1 / S5.2).

    `tau` and a given `noise` are on z0's device already: the training step draws them there
    (`robot_dift.rng.KeyedRandom`, the one owner of that rule); nothing here moves them."""
    if noise is not None:
        eps = noise.to(dtype=z0.dtype)
    else:
        eps = torch.randn(z0.shape, generator=generator, device=z0.device, dtype=z0.dtype)
    return scheduler.add_noise(z0, eps, tau)


class TeacherUNet(nn.Module):
    def __init__(
        self, unet: UNet2DConditionModel, scheduler: DDPMScheduler, tau_low: int = 1, tau_high: int = 999
    ):
        super().__init__()
        self.extractor = UNetFeatureExtractor(unet, early_stop=True)
        self.extractor.requires_grad_(False).eval()
        self.scheduler = scheduler
        n_train = int(scheduler.config.num_train_timesteps)
        if not 0 <= tau_low <= tau_high < n_train:
            raise ValueError(
                f"tau range [{tau_low}, {tau_high}] must lie within the scheduler's [0, {n_train - 1}]"
            )
        self.tau_low, self.tau_high = tau_low, tau_high

    def train(self, mode: bool = True):  # frozen by construction
        return super().train(False)

    def map_channels(self) -> dict[str, int]:
        return self.extractor.map_channels()

    @torch.no_grad()
    def forward(
        self,
        z0: torch.Tensor,
        text_emb: torch.Tensor,
        maps: Sequence[str],
        tau: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
        noise: torch.Tensor | None = None,
    ) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        """Teacher maps f^(k)_tau at z_tau built from z0 (N, c, h, w); returns (maps, tau (N,)).
        A given `tau` (and `noise`) is on z0's device (drawn there by the caller); else drawn there."""
        if tau is None:
            tau = sample_tau(z0.shape[0], self.tau_low, self.tau_high, z0.device, generator)
        z_tau = noise_latents(self.scheduler, z0, tau, generator, noise)  # (N, c, h, w)
        return self.extractor(z_tau, tau, text_emb.to(z0.dtype), maps), tau
