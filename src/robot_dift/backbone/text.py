"""Frozen text encoders with a per-caption cache: each distinct caption is encoded once."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn
from transformers import CLIPTextModel, PreTrainedTokenizerBase


class CachedTextEncoder(nn.Module):
    """captions -> token embeddings (N, L, D) from a frozen CLIP text tower, cached per caption.

    L is the tokenizer's padded length (77 for CLIP); the last hidden state is returned, as SD2.1's
    U-Net conditioning and the readout's query tokens both use it. The cache lives on the model's
    device/dtype and is cleared when either changes.
    """

    def __init__(self, tokenizer: PreTrainedTokenizerBase, text_model: CLIPTextModel, max_length: int = 77):
        super().__init__()
        self.tokenizer = tokenizer
        self.text_model = text_model.requires_grad_(False).eval()
        self.max_length = max_length
        self._cache: dict[str, torch.Tensor] = {}
        self._cache_key: tuple | None = None

    def train(self, mode: bool = True):  # frozen by construction
        return super().train(False)

    @property
    def dim(self) -> int:
        return int(self.text_model.config.hidden_size)

    @property
    def cache_size(self) -> int:
        return len(self._cache)

    def clear_cache(self) -> None:
        self._cache.clear()

    @torch.no_grad()
    def _encode(self, captions: list[str]) -> torch.Tensor:
        tokens = self.tokenizer(
            captions, padding="max_length", max_length=self.max_length, truncation=True, return_tensors="pt"
        )
        device = next(self.text_model.parameters()).device
        return self.text_model(input_ids=tokens.input_ids.to(device)).last_hidden_state  # (n, L, D)

    def forward(self, captions: Sequence[str]) -> torch.Tensor:
        if isinstance(captions, str):
            raise TypeError("captions must be a sequence of strings, one per batch entry; got a single str")
        param = next(self.text_model.parameters())
        key = (param.device, param.dtype)
        if key != self._cache_key:
            self._cache.clear()
            self._cache_key = key
        new = sorted({c for c in captions if c not in self._cache})
        if new:
            for caption, emb in zip(new, self._encode(new), strict=True):
                self._cache[caption] = emb
        return torch.stack([self._cache[c] for c in captions])  # (N, L, D)
