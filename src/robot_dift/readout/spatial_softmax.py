"""Diffusion Policy's readout: a spatial softmax over learned keypoint maps, per view (Chi et al.).

robomimic's SpatialSoftmax: `num_keypoints` 1x1-conv maps, each softmax-normalised over the
grid, reduced to its expected (x, y); each view's keypoints -> Linear; the views' features are
concatenated. It is the native readout of `resnet18-gn` (and a readout any encoder can feed).

Language: the policy is multi-task, so the instruction's frozen CLIP text tokens are mean-pooled
and projected into the embedding (the same text tower the language readout uses).

    readout(visual (N, V, C, H, W), text (N, L, C_l)) -> (N, out_dim)
"""

from __future__ import annotations

import torch
from einops import rearrange
from torch import nn


class SpatialSoftmax(nn.Module):
    """Feature map (N, C, H, W) -> expected (x, y) of `num_keypoints` softmax maps: (N, 2K)."""

    def __init__(self, channels: int, num_keypoints: int = 32):
        super().__init__()
        self.keypoints = nn.Conv2d(channels, num_keypoints, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n, _, h, w = x.shape
        attn = self.keypoints(x).flatten(2).softmax(-1)  # (N, K, HW)
        ys, xs = torch.meshgrid(
            torch.linspace(-1, 1, h, device=x.device),
            torch.linspace(-1, 1, w, device=x.device),
            indexing="ij",
        )
        grid = torch.stack([xs.flatten(), ys.flatten()], -1).to(attn.dtype)  # (HW, 2)
        return (attn @ grid).flatten(1)  # (N, 2K)


class SpatialSoftmaxReadout(nn.Module):
    """Per-view keypoints -> Linear, views concatenated, + projected mean text token -> (N, out_dim)."""

    def __init__(
        self,
        channels: int,
        n_views: int,
        text_dim: int,
        num_keypoints: int = 32,
        view_dim: int = 64,
        out_dim: int = 256,
    ):
        super().__init__()
        self.out_dim = out_dim
        self.softmax = SpatialSoftmax(channels, num_keypoints)
        self.view_proj = nn.Linear(2 * num_keypoints, view_dim)
        self.text_proj = nn.Sequential(nn.LayerNorm(text_dim), nn.Linear(text_dim, view_dim))
        self.out = nn.Sequential(
            nn.Linear((n_views + 1) * view_dim, out_dim), nn.Mish(), nn.Linear(out_dim, out_dim)
        )

    def forward(self, visual: torch.Tensor, text: torch.Tensor) -> torch.Tensor:
        # visual (N, V, C, H, W), text (N, L, C_l)
        n = visual.shape[0]
        views = self.view_proj(self.softmax(rearrange(visual, "n v c h w -> (n v) c h w")))  # (N V, D)
        feats = torch.cat([views.reshape(n, -1), self.text_proj(text.mean(1))], dim=-1)  # (N, (V+1) D)
        return self.out(feats)


class MapSelect(nn.Module):
    """The 'fusion' of a readout that reads one raw map: {name: (N, C, H, W)} -> that map."""

    def __init__(self, name: str, channels: int):
        super().__init__()
        self.name, self.out_channels = name, channels

    def forward(self, features) -> torch.Tensor:
        return features[self.name]
