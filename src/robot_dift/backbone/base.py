"""The backbone interface: images (+ instruction text) -> named feature maps.

S2-FPN, the language readout and the policy head only ever see this interface, so a controlled
encoder swap (Robot-DIFT, raw noisy DIFT, DINOv2/v3 layers, CLIP, SigLIP, a ResNet) changes
nothing downstream.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence

import torch
from torch import nn


class FeatureBackbone(nn.Module, ABC):
    """images (N, 3, H, W) float in [0, 1] (+ N instructions) -> {map name: (N, C_k, H_k, W_k)}.

    Subclasses set `maps` (the names they return, in the order the readout expects: coarse to
    fine) and implement `map_channels()` and `forward`. `trainable` says whether the backbone's
    own weights take optimiser steps (Stage I Student: yes; Stage II, frozen baselines: no).
    """

    maps: tuple[str, ...]

    @abstractmethod
    def map_channels(self) -> dict[str, int]:
        """Channels of every map in `maps`."""

    @abstractmethod
    def forward(
        self, images: torch.Tensor, texts: Sequence[str] | None = None
    ) -> dict[str, torch.Tensor]: ...

    def freeze(self) -> FeatureBackbone:
        """Freeze by construction: no gradients, eval mode that `train()` cannot undo."""
        self.requires_grad_(False)
        self._frozen = True
        self.eval()
        return self

    @property
    def frozen(self) -> bool:
        return getattr(self, "_frozen", False)

    def train(self, mode: bool = True):
        return super().train(False if self.frozen else mode)
