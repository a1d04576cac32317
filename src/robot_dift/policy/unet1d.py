"""ConditionalUnet1D: the Diffusion Policy denoiser (Chi et al.; docs/facts.md section 3).

A 1D temporal U-Net over the action trajectory (B, H, Da); every residual block is FiLM-
conditioned (scale and bias) on [diffusion-step embedding, flattened observation features].
down_dims [256, 512, 1024], kernel 5, GroupNorm 8, Mish, step embedding 128 (paper Table S1).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn


class SinusoidalPosEmb(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.dim = dim

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        freqs = torch.exp(torch.arange(half, device=x.device) * -(math.log(10000) / (half - 1)))
        emb = x.float()[:, None] * freqs[None, :]  # (B, half)
        return torch.cat([emb.sin(), emb.cos()], dim=-1)  # (B, dim)


class Conv1dBlock(nn.Module):
    def __init__(self, c_in: int, c_out: int, kernel: int, groups: int = 8):
        super().__init__()
        self.block = nn.Sequential(
            nn.Conv1d(c_in, c_out, kernel, padding=kernel // 2), nn.GroupNorm(groups, c_out), nn.Mish()
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.block(x)


class ConditionalResidualBlock1D(nn.Module):
    def __init__(
        self,
        c_in: int,
        c_out: int,
        cond_dim: int,
        kernel: int = 5,
        groups: int = 8,
        cond_predict_scale: bool = True,
    ):
        super().__init__()
        self.blocks = nn.ModuleList(
            [Conv1dBlock(c_in, c_out, kernel, groups), Conv1dBlock(c_out, c_out, kernel, groups)]
        )
        self.c_out, self.cond_predict_scale = c_out, cond_predict_scale
        self.cond_encoder = nn.Sequential(
            nn.Mish(), nn.Linear(cond_dim, 2 * c_out if cond_predict_scale else c_out)
        )
        self.residual = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        # x (B, c_in, T), cond (B, cond_dim)
        out = self.blocks[0](x)  # (B, c_out, T)
        embed = self.cond_encoder(cond)[..., None]  # (B, 2 c_out | c_out, 1)
        if self.cond_predict_scale:
            scale, bias = embed.split(self.c_out, dim=1)
            out = scale * out + bias  # FiLM
        else:
            out = out + embed
        out = self.blocks[1](out)
        return out + self.residual(x)


class ConditionalUnet1D(nn.Module):
    def __init__(
        self,
        input_dim: int,
        global_cond_dim: int,
        step_embed_dim: int = 128,
        down_dims: Sequence[int] = (256, 512, 1024),
        kernel_size: int = 5,
        n_groups: int = 8,
        cond_predict_scale: bool = True,
    ):
        super().__init__()
        dims = [input_dim, *down_dims]
        in_out = list(zip(dims[:-1], dims[1:], strict=True))
        self.step_encoder = nn.Sequential(
            SinusoidalPosEmb(step_embed_dim),
            nn.Linear(step_embed_dim, 4 * step_embed_dim),
            nn.Mish(),
            nn.Linear(4 * step_embed_dim, step_embed_dim),
        )
        cond_dim = step_embed_dim + global_cond_dim
        block = lambda a, b: ConditionalResidualBlock1D(
            a, b, cond_dim, kernel_size, n_groups, cond_predict_scale
        )
        mid = down_dims[-1]
        self.mid_modules = nn.ModuleList([block(mid, mid), block(mid, mid)])
        self.down_modules = nn.ModuleList()
        for i, (c_in, c_out) in enumerate(in_out):
            last = i == len(in_out) - 1
            self.down_modules.append(
                nn.ModuleList(
                    [
                        block(c_in, c_out),
                        block(c_out, c_out),
                        nn.Conv1d(c_out, c_out, 3, 2, 1) if not last else nn.Identity(),
                    ]
                )
            )
        self.up_modules = nn.ModuleList()
        for c_in, c_out in reversed(in_out[1:]):  # every up level undoes one of the downsamplings
            self.up_modules.append(
                nn.ModuleList(
                    [block(2 * c_out, c_in), block(c_in, c_in), nn.ConvTranspose1d(c_in, c_in, 4, 2, 1)]
                )
            )
        self.final_conv = nn.Sequential(
            Conv1dBlock(down_dims[0], down_dims[0], kernel_size, n_groups),
            nn.Conv1d(down_dims[0], input_dim, 1),
        )

    def forward(
        self, sample: torch.Tensor, timestep: torch.Tensor | int, global_cond: torch.Tensor
    ) -> torch.Tensor:
        """sample (B, H, Da), timestep scalar or (B,), global_cond (B, G) -> epsilon prediction (B, H, Da)."""
        x = sample.transpose(1, 2)  # (B, Da, H)
        t = torch.as_tensor(timestep, device=sample.device)
        t = t.expand(sample.shape[0]) if t.ndim <= 1 and t.numel() == 1 else t
        cond = torch.cat(
            [self.step_encoder(t.reshape(-1)).to(global_cond.dtype), global_cond], dim=-1
        )  # (B, C)
        skips = []
        for res1, res2, down in self.down_modules:
            x = res2(res1(x, cond), cond)
            skips.append(x)
            x = down(x)
        for res in self.mid_modules:
            x = res(x, cond)
        for res1, res2, up in self.up_modules:
            x = torch.cat([x, skips.pop()], dim=1)
            x = up(res2(res1(x, cond), cond))
        return self.final_conv(x).transpose(1, 2)  # (B, H, Da)
