"""Diffusion Policy's standard image encoder: ResNet-18 with GroupNorm + spatial softmax, from scratch.

The reference the field compares against (Chi et al.; robomimic's ResNet18Conv + SpatialSoftmax):
BatchNorm replaced by GroupNorm (channels // 16 groups), global pooling replaced by a spatial
softmax over `num_keypoints` learned keypoint maps, each view's keypoints (x, y) -> Linear; the
views' features are concatenated. `width` 64 is ResNet-18; a smaller width is "a narrower ResNet
of the same design" and is named so (e.g. ResNet-18/2 at width 32).

Language: the policy is multi-task, so the instruction's frozen CLIP text tokens are mean-pooled
and projected into the embedding (the same text tower the Robot-DIFT readout uses).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from einops import rearrange
from torch import nn

from robot_dift.backbone.base import FeatureBackbone

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def _gn(channels: int) -> nn.GroupNorm:
    return nn.GroupNorm(max(1, channels // 16), channels)


class BasicBlock(nn.Module):
    def __init__(self, c_in: int, c_out: int, stride: int):
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.norm1 = _gn(c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.norm2 = _gn(c_out)
        self.down = None
        if stride != 1 or c_in != c_out:
            self.down = nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride, bias=False), _gn(c_out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = F.relu(self.norm1(self.conv1(x)))
        out = self.norm2(self.conv2(out))
        return F.relu(out + (self.down(x) if self.down is not None else x))


class ResNetGN(FeatureBackbone):
    """ResNet-18 layout (2-2-2-2 BasicBlocks) with GroupNorm; maps: {"res4": (N, 8 width, H/32, W/32)}."""

    def __init__(self, width: int = 64):
        super().__init__()
        self.width = width
        self.maps = ("res4",)
        self.stem = nn.Sequential(
            nn.Conv2d(3, width, 7, 2, 3, bias=False), _gn(width), nn.ReLU(), nn.MaxPool2d(3, 2, 1)
        )
        widths = [width, 2 * width, 4 * width, 8 * width]
        layers, c_in = [], width
        for i, c in enumerate(widths):
            layers.append(nn.Sequential(BasicBlock(c_in, c, 1 if i == 0 else 2), BasicBlock(c, c, 1)))
            c_in = c
        self.layers = nn.Sequential(*layers)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def map_channels(self) -> dict[str, int]:
        return {"res4": 8 * self.width}

    def forward(self, images: torch.Tensor, texts: Sequence[str] | None = None) -> dict[str, torch.Tensor]:
        x = (images - self.mean) / self.std  # (N, 3, H, W), images in [0, 1]
        return {"res4": self.layers(self.stem(x))}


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
