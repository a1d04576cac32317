"""S2-FPN (paper Eq. 6 and Eqs. S4.3-S4.5) and the ablation readouts it is compared with.

    P_i = L_i(F_i)                      1x1 lateral conv -> GroupNorm -> GELU, to width C
    M_1 = P_1
    M_i = rho_i(Concat[Up(M_{i-1}), P_i])  i = 2..L, Up = bilinear to P_i's resolution
    M_v = rho_out(M_L)

Maps are given coarse to fine (default us3, us6, us8); equal resolutions are allowed (us6/us8,
or DINOv2 layers). rho_i: 1x1 conv 2C -> C, then a residual block
x + GELU(GN(Conv3x3(GELU(GN(Conv3x3 x))))); rho_out is the same residual block at width C.

Ablations (paper Table 2): mode="single" (one map: lateral + rho_out) and mode="concat" (all
maps upsampled to the finest resolution, concatenated, one 1x1 lateral to C, then rho_out).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

from robot_dift.config import Config, set_frozen

FPNMode = Literal["s2fpn", "single", "concat"]


@dataclass(frozen=True)
class FPNConfig(Config):
    maps: tuple[str, ...] = ("us3", "us6", "us8")  # coarse to fine
    width: int = 256  # C
    mode: FPNMode = "s2fpn"
    groups: int = 32  # GroupNorm groups

    def __post_init__(self):
        set_frozen(self, "maps", tuple(self.maps))
        if self.mode not in ("s2fpn", "single", "concat"):
            raise ValueError(f"{self.mode=}; allowed: 's2fpn', 'single', 'concat'")
        if not self.maps:
            raise ValueError("FPNConfig.maps is empty; give at least one map name")
        if self.mode == "single" and len(self.maps) != 1:
            raise ValueError(f"mode='single' reads exactly one map; got {self.maps=}")
        if self.width % self.groups:
            raise ValueError(f"{self.width=} must be divisible by {self.groups=}")


def _conv_gn_gelu(c_in: int, c_out: int, kernel: int, groups: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, kernel, padding=kernel // 2), nn.GroupNorm(groups, c_out), nn.GELU()
    )


class ResidualConvBlock(nn.Module):
    def __init__(self, channels: int, groups: int):
        super().__init__()
        self.body = nn.Sequential(
            _conv_gn_gelu(channels, channels, 3, groups), _conv_gn_gelu(channels, channels, 3, groups)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.body(x)


class FusionBlock(nn.Module):
    """rho_i: Concat[Up(M_{i-1}), P_i] (2C) -> C."""

    def __init__(self, channels: int, groups: int):
        super().__init__()
        self.reduce = nn.Conv2d(2 * channels, channels, 1)
        self.block = ResidualConvBlock(channels, groups)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.block(self.reduce(x))


def _upsample_to(x: torch.Tensor, size: Sequence[int]) -> torch.Tensor:
    if tuple(x.shape[-2:]) == tuple(size):
        return x
    return F.interpolate(x, size=tuple(size), mode="bilinear", align_corners=False)


class S2FPN(nn.Module):
    """{name: F_i (N, C_i, H_i, W_i)} -> M_v (N, C, H_L, W_L) at the finest map's resolution."""

    def __init__(self, config: FPNConfig, in_channels: Mapping[str, int]):
        super().__init__()
        missing = [m for m in config.maps if m not in in_channels]
        if missing:
            raise ValueError(
                f"FPN maps {missing} are not produced by the backbone; it has {list(in_channels)}"
            )
        self.config = config
        c, g = config.width, config.groups
        if config.mode == "concat":
            self.laterals = nn.ModuleDict(
                {"concat": _conv_gn_gelu(sum(in_channels[m] for m in config.maps), c, 1, g)}
            )
        else:
            self.laterals = nn.ModuleDict({m: _conv_gn_gelu(in_channels[m], c, 1, g) for m in config.maps})
        self.fusions = (
            nn.ModuleList(FusionBlock(c, g) for _ in config.maps[1:]) if config.mode == "s2fpn" else None
        )
        self.out_block = ResidualConvBlock(c, g)

    @property
    def out_channels(self) -> int:
        return self.config.width

    def forward(self, features: Mapping[str, torch.Tensor]) -> torch.Tensor:
        maps = [features[m] for m in self.config.maps]
        sizes = [tuple(f.shape[-2:]) for f in maps]
        if any(b[0] < a[0] or b[1] < a[1] for a, b in zip(sizes, sizes[1:], strict=False)):
            raise ValueError(f"FPN maps {self.config.maps} must be ordered coarse to fine; got sizes {sizes}")
        if self.config.mode == "concat":
            fine = sizes[-1]
            return self.out_block(
                self.laterals["concat"](torch.cat([_upsample_to(f, fine) for f in maps], 1))
            )
        p = [
            self.laterals[m](f) for m, f in zip(self.config.maps, maps, strict=True)
        ]  # each (N, C, H_i, W_i)
        m = p[0]
        for fusion, p_i in zip(self.fusions or [], p[1:], strict=True):
            m = fusion(torch.cat([_upsample_to(m, p_i.shape[-2:]), p_i], dim=1))  # Eq. S4.4
        return self.out_block(m)  # Eq. S4.5
