"""Timestep-conditioned projection heads g_phi^(k)(s, tau) (paper Eq. 2; docs/facts.md section 2).

CleanDIFT-style: a per-token MLP over channels (1x1, no spatial mixing). The timestep tau/999 goes
through Gaussian Fourier features (256) -> Linear -> a small mapping MLP shared by all heads. Each
head is `n_blocks` residual blocks of [adaptive RMSNorm (scale = 1 + Linear(cond), zero-init) ->
SwiGLU(C -> C) -> zero-init Linear(C -> C)], so every head is exactly the identity at
initialisation. Training-only: dropped at deployment.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
import torch.nn.functional as F
from diffusers.models.embeddings import GaussianFourierProjection
from torch import nn


class TimeConditioning(nn.Module):
    """tau (N,) in [0, max_tau] -> cond (N, D): Fourier features -> Linear -> mapping MLP."""

    def __init__(
        self, dim: int = 256, fourier_features: int = 256, scale: float = 16.0, max_tau: float = 999.0
    ):
        super().__init__()
        if fourier_features % 2:
            raise ValueError(f"fourier_features must be even; got {fourier_features}")
        self.max_tau = max_tau
        self.fourier = GaussianFourierProjection(
            fourier_features // 2, scale=scale, log=False, flip_sin_to_cos=True
        )
        self.proj = nn.Linear(fourier_features, dim)
        self.mapping = nn.Sequential(nn.SiLU(), nn.Linear(dim, dim), nn.SiLU(), nn.Linear(dim, dim))

    def forward(self, tau: torch.Tensor) -> torch.Tensor:
        x = self.fourier(tau.float() / self.max_tau)  # (N, F)
        return self.mapping(self.proj(x))  # (N, D)


class AdaRMSNorm(nn.Module):
    def __init__(self, channels: int, cond_dim: int, eps: float = 1e-6):
        super().__init__()
        self.eps = eps
        self.to_scale = nn.Linear(cond_dim, channels)
        nn.init.zeros_(self.to_scale.weight)
        nn.init.zeros_(self.to_scale.bias)

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        # x (N, T, C), cond (N, D)
        x = x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + self.eps)
        return x * (1.0 + self.to_scale(cond))[:, None, :]


class HeadBlock(nn.Module):
    def __init__(self, channels: int, cond_dim: int):
        super().__init__()
        self.norm = AdaRMSNorm(channels, cond_dim)
        self.gate_value = nn.Linear(channels, 2 * channels)  # SwiGLU(C -> C)
        self.out = nn.Linear(channels, channels)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        gate, value = self.gate_value(self.norm(x, cond)).chunk(2, dim=-1)  # (N, T, C) each
        return x + self.out(F.silu(gate) * value)


class ProjectionHead(nn.Module):
    def __init__(self, channels: int, cond_dim: int, n_blocks: int = 3):
        super().__init__()
        self.blocks = nn.ModuleList(HeadBlock(channels, cond_dim) for _ in range(n_blocks))

    def forward(self, s: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        n, c, h, w = s.shape
        x = s.flatten(2).transpose(1, 2)  # (N, HW, C) tokens
        for block in self.blocks:
            x = block(x, cond)
        return x.transpose(1, 2).reshape(n, c, h, w)


class ProjectionHeads(nn.Module):
    """One head per aligned map, sharing the time conditioning: {k: s^(k)}, tau -> {k: g_phi^(k)(s^(k), tau)}."""

    def __init__(
        self,
        map_channels: Mapping[str, int],
        cond_dim: int = 256,
        n_blocks: int = 3,
        fourier_features: int = 256,
        max_tau: float = 999.0,
    ):
        super().__init__()
        self.maps = tuple(map_channels)
        self.time = TimeConditioning(cond_dim, fourier_features, max_tau=max_tau)
        self.heads = nn.ModuleDict(
            {k: ProjectionHead(c, cond_dim, n_blocks) for k, c in map_channels.items()}
        )

    def forward(self, features: Mapping[str, torch.Tensor], tau: torch.Tensor) -> dict[str, torch.Tensor]:
        cond = self.time(tau)  # (N, D); tau is on the maps' device (drawn there: robot_dift.rng)
        return {k: self.heads[k](features[k], cond.to(features[k].dtype)) for k in self.maps}
