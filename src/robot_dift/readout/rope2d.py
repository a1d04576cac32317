"""2D rotary position embedding (RoPE; Su et al., axial 2D variant of Heo et al.).

The head dimension is split in two halves: the first is rotated by the token's row, the second
by its column, each with the standard 1D RoPE frequencies theta^(-2i/d). For a query at p and a
key at p' both rotated, <R(p) q, R(p') k> depends only on p - p'.
"""

from __future__ import annotations

import torch
from torch import nn


def grid_positions(height: int, width: int, device: torch.device | str = "cpu") -> torch.Tensor:
    """(H*W, 2) float (row, col) of a row-major flattened H x W map."""
    rows, cols = torch.meshgrid(
        torch.arange(height, device=device), torch.arange(width, device=device), indexing="ij"
    )
    return torch.stack([rows.flatten(), cols.flatten()], dim=-1).float()


def _rotate_half(x: torch.Tensor) -> torch.Tensor:
    x1, x2 = x[..., 0::2], x[..., 1::2]
    return torch.stack([-x2, x1], dim=-1).flatten(-2)


class RoPE2D(nn.Module):
    def __init__(self, head_dim: int, theta: float = 100.0):
        super().__init__()
        if head_dim % 4:
            raise ValueError(f"2D RoPE needs head_dim divisible by 4; got {head_dim=}")
        quarter = head_dim // 4
        inv_freq = theta ** (-torch.arange(quarter).float() / quarter)  # (d/4,)
        self.register_buffer("inv_freq", inv_freq, persistent=False)

    def forward(self, x: torch.Tensor, positions: torch.Tensor) -> torch.Tensor:
        """x (..., T, d), positions (T, 2) -> x rotated by each token's (row, col)."""
        angles = positions[:, :, None].to(self.inv_freq) * self.inv_freq  # (T, 2, d/4)
        angles = angles.repeat_interleave(2, dim=-1).flatten(1)  # (T, d): row angles, then col angles
        cos, sin = angles.cos().to(x.dtype), angles.sin().to(x.dtype)
        return x * cos + _rotate_half(x) * sin
