"""Student f_theta (paper Eq. 1 setup): a weight copy of the Teacher U-Net fed the clean latent z0.

The Student is timestep-free for the user: it runs at one learned scalar timestep t_s
(initialised at 261, docs/facts.md section 2), the same for every input, so in eval mode it is a
deterministic single-pass function of (z0, caption). Timestep conditioning of the alignment lives
only in the projection heads g_phi (robot_dift.distill.heads).
"""

from __future__ import annotations

import copy
from collections.abc import Sequence

import torch
from diffusers import UNet2DConditionModel
from torch import nn

from robot_dift.backbone.unet_maps import UNetFeatureExtractor


class StudentUNet(nn.Module):
    def __init__(
        self,
        unet: UNet2DConditionModel,
        timestep_init: float = 261.0,
        learn_timestep: bool = True,
        early_stop: bool = True,
        copy_weights: bool = True,
    ):
        super().__init__()
        unet = copy.deepcopy(unet) if copy_weights else unet  # theta <- theta_0
        unet.requires_grad_(True).train()  # trainable even when copied from a frozen Teacher
        self.extractor = UNetFeatureExtractor(unet, early_stop=early_stop)
        self.timestep = nn.Parameter(torch.tensor(float(timestep_init)), requires_grad=learn_timestep)

    @property
    def unet(self) -> UNet2DConditionModel:
        return self.extractor.unet

    def map_channels(self) -> dict[str, int]:
        return self.extractor.map_channels()

    def forward(
        self, z0: torch.Tensor, text_emb: torch.Tensor, maps: Sequence[str]
    ) -> dict[str, torch.Tensor]:
        """z0 (N, c, h, w) clean latent, text_emb (N, L, D) -> {map: s^(k) (N, C_k, H_k, W_k)}."""
        # fp32 on purpose: in bf16, 261 rounds to 260; diffusers builds the time embedding in fp32 itself
        timestep = self.timestep.float().expand(z0.shape[0])  # (N,) one learned value
        return self.extractor(z0, timestep, text_emb.to(z0.dtype), maps)
