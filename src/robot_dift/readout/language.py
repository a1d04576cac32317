"""Language-conditioned cross-attention readout (paper Sec. 2.2 "Policy interface", S4.3-S4.4).

    X_v = flatten(M_v^(m))                    (B, HW, C_v) per view m
    X^_v = psi_v(LN(X_v)), X^_l = psi_l(LN(X_l))   adapters to width C (X_l: frozen CLIP text tokens)
    H~^(m) = X^_l + MHA(q = X^_l, k = RoPE2D(X^_v^(m)), v = X^_v^(m))   text tokens are queries
    H~ = max_m H~^(m)                         element-wise max over views
    H = TransformerBlock(H~)                  (B, N_l, C)
    e = MLP(flatten(H))                       (B, out_dim) observation embedding

RoPE is applied to the visual keys only; text queries stay unrotated (the authors' choice,
docs/facts.md section 2), so attention sees each visual token's image position. `rope="keys_values"`
rotates the values too, so the pooled tokens themselves carry the attended positions (the
paper's "add 2D RoPE ... to preserve spatial coordinates" read literally, with key = value);
"none" is the no-position ablation.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from einops import rearrange
from torch import nn

from robot_dift.config import Config, set_frozen
from robot_dift.readout.rope2d import RoPE2D, grid_positions

ROPE_MODES = ("keys", "keys_values", "none")


@dataclass(frozen=True)
class ReadoutConfig(Config):
    width: int = 256  # C
    heads: int = 8
    layers: int = 1  # Transformer blocks after the view max
    mlp_hidden: tuple[int, ...] = (1024, 512)
    out_dim: int = 512
    text_tokens: int = 77  # N_l
    rope: Literal["keys", "keys_values", "none"] = "keys"
    rope_theta: float = 100.0
    dropout: float = 0.0

    def __post_init__(self):
        set_frozen(self, "mlp_hidden", tuple(self.mlp_hidden))
        if self.width % self.heads:
            raise ValueError(f"{self.width=} must be divisible by {self.heads=}")
        if self.rope not in ROPE_MODES:
            raise ValueError(f"{self.rope=}; allowed: {', '.join(map(repr, ROPE_MODES))}")
        if self.rope != "none" and (self.width // self.heads) % 4:
            raise ValueError(f"2D RoPE needs head dim divisible by 4; got {self.width // self.heads}")


class CrossAttention(nn.Module):
    def __init__(
        self, width: int, heads: int, rope: RoPE2D | None, dropout: float = 0.0, rope_values: bool = False
    ):
        super().__init__()
        self.heads, self.rope, self.dropout, self.rope_values = heads, rope, dropout, rope_values
        self.q = nn.Linear(width, width)
        self.kv = nn.Linear(width, 2 * width)
        self.out = nn.Linear(width, width)

    def forward(
        self, queries: torch.Tensor, tokens: torch.Tensor, positions: torch.Tensor | None
    ) -> torch.Tensor:
        # queries (N, L, C), tokens (N, T, C), positions (T, 2)
        q = rearrange(self.q(queries), "n l (h d) -> n h l d", h=self.heads)
        k, v = rearrange(self.kv(tokens), "n t (two h d) -> two n h t d", two=2, h=self.heads)
        if self.rope is not None:
            k = self.rope(k, positions)
            if self.rope_values:
                v = self.rope(v, positions)
        x = F.scaled_dot_product_attention(q, k, v, dropout_p=self.dropout if self.training else 0.0)
        return self.out(rearrange(x, "n h l d -> n l (h d)"))


class TransformerBlock(nn.Module):
    def __init__(self, width: int, heads: int, dropout: float = 0.0):
        super().__init__()
        self.norm1 = nn.LayerNorm(width)
        self.attn = nn.MultiheadAttention(width, heads, dropout=dropout, batch_first=True)
        self.norm2 = nn.LayerNorm(width)
        self.mlp = nn.Sequential(nn.Linear(width, 4 * width), nn.GELU(), nn.Linear(4 * width, width))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.norm1(x)
        x = x + self.attn(h, h, h, need_weights=False)[0]
        return x + self.mlp(self.norm2(x))


class LanguageReadout(nn.Module):
    """(visual maps (B, V, C_v, H, W), text tokens (B, N_l, C_l)) -> observation embedding (B, out_dim)."""

    def __init__(self, config: ReadoutConfig, visual_dim: int, text_dim: int):
        super().__init__()
        self.config = config
        c = config.width
        self.visual_adapter = nn.Sequential(
            nn.LayerNorm(visual_dim), nn.Linear(visual_dim, c)
        )  # psi_v(LN(.))
        self.text_adapter = nn.Sequential(nn.LayerNorm(text_dim), nn.Linear(text_dim, c))  # psi_l(LN(.))
        rope = RoPE2D(c // config.heads, config.rope_theta) if config.rope != "none" else None
        self.cross_attn = CrossAttention(
            c, config.heads, rope, config.dropout, rope_values=config.rope == "keys_values"
        )
        self.blocks = nn.ModuleList(
            TransformerBlock(c, config.heads, config.dropout) for _ in range(config.layers)
        )
        dims = (config.text_tokens * c, *config.mlp_hidden, config.out_dim)
        layers: list[nn.Module] = []
        for i, (a, b) in enumerate(zip(dims[:-1], dims[1:], strict=True)):
            layers.append(nn.Linear(a, b))
            if i < len(dims) - 2:
                layers.append(nn.GELU())
        self.mlp = nn.Sequential(*layers)

    @property
    def out_dim(self) -> int:
        return self.config.out_dim

    def per_view_tokens(self, visual: torch.Tensor, text: torch.Tensor) -> torch.Tensor:
        """H~^(m) for every view: visual (B, V, C_v, H, W), text (B, N_l, C_l) -> (B, V, N_l, C)."""
        b, n_views, _, h, w = visual.shape
        if text.shape[0] != b or text.shape[1] != self.config.text_tokens:
            raise ValueError(
                f"text tokens must be (B={b}, N_l={self.config.text_tokens}, C_l); got {tuple(text.shape)}"
            )
        x_v = self.visual_adapter(rearrange(visual, "b v c h w -> (b v) (h w) c"))  # (BV, HW, C)
        x_l = self.text_adapter(text)  # (B, N_l, C)
        x_l_views = x_l.repeat_interleave(n_views, dim=0)  # (BV, N_l, C)
        positions = grid_positions(h, w, visual.device)  # (HW, 2)
        h_views = x_l_views + self.cross_attn(x_l_views, x_v, positions)  # (BV, N_l, C)
        return rearrange(h_views, "(b v) l c -> b v l c", b=b)

    def forward(self, visual: torch.Tensor, text: torch.Tensor) -> torch.Tensor:
        h = self.per_view_tokens(visual, text).amax(dim=1)  # (B, N_l, C): element-wise max over views
        for block in self.blocks:
            h = block(h)
        return self.mlp(h.flatten(1))  # (B, out_dim)
