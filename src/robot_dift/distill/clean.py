"""Manifold Distillation against a clean-input Teacher (Robot-DINO; paper Table 1, Table S4).

The same recipe as Robot-DIFT's Stage I (Eqs. 2-4: per-map projection heads, 1 - cos over
tokens, annealed lambda(t)), with the Teacher a frozen copy of the Student's encoder taken at the
start of Stage I and fed the *same clean input*: there is no noise, so there is no tau to sample.
The heads keep their time conditioning at a constant tau = 0 (a learned constant modulation), so
one head design serves both recipes. At initialisation the Student equals the Teacher and every
head is the identity: the loss starts at exactly 0 and measures drift from the pretrained
features as policy gradients move the Student.
"""

from __future__ import annotations

import copy

import torch
from torch import nn

from robot_dift.distill.alignment import alignment_loss, cosine_alignment_terms
from robot_dift.distill.heads import ProjectionHeads


class CleanAlignment(nn.Module):
    def __init__(self, teacher: nn.Module, config):
        """`teacher`: an encoder (robot_dift.encoders.base.Encoder), frozen here by construction."""
        super().__init__()
        self.config = config
        self.teacher = teacher.freeze()
        channels = teacher.map_channels()
        missing = [k for k in config.maps if k not in channels]
        if missing:
            raise ValueError(
                f"aligned map(s) {missing} do not exist in the Teacher; it has {', '.join(channels)}"
            )
        self.heads = ProjectionHeads(
            {k: channels[k] for k in config.maps}, config.head_cond_dim, config.head_blocks
        )

    @classmethod
    def from_student(cls, student: nn.Module, config) -> CleanAlignment:
        """Teacher = a frozen copy of the Student encoder as it is at the start of Stage I."""
        return cls(copy.deepcopy(student), config)

    @property
    def maps(self) -> tuple[str, ...]:
        return self.config.maps

    def train(self, mode: bool = True):
        super().train(mode)
        self.teacher.eval()  # frozen by construction
        return self

    def align(self, features, rng=None) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """L_align for one Student pass (`EncoderOutput`); `rng` is unused (nothing is random)."""
        x = features.inputs  # the Student's own (clean) model inputs
        with torch.no_grad():
            teacher_maps = self.teacher.forward_inputs(x, None, self.config.maps).maps
        tau = torch.zeros(x.shape[0], device=x.device)  # no noise level: a constant conditioning
        projected = self.heads({k: features.maps[k] for k in self.config.maps}, tau)
        loss, terms = alignment_loss(projected, teacher_maps, self.config.map_weights)
        logs = {f"align/{k}": t.detach() for k, t in terms.items()}
        with torch.no_grad():
            raw = cosine_alignment_terms({k: features.maps[k] for k in self.config.maps}, teacher_maps)
        logs.update({f"raw_cos/{k}": 1.0 - t for k, t in raw.items()})
        return loss, logs
