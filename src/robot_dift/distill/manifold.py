"""Manifold Distillation: Teacher + projection heads + alignment loss, training-only (paper Sec. 2.1).

Holds the frozen Teacher and the heads g_phi; given the Student's maps s^(k) for the clean latent
z0 it builds z_tau (one tau per view), runs the Teacher, projects the Student maps and returns
L_align with its per-map terms. Only the heads here take optimiser steps
(`trainable_parameters()`); the Teacher is frozen by construction. Nothing in this module is
exported with the deployable backbone.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from dataclasses import dataclass, field

import torch
from diffusers import DDPMScheduler, UNet2DConditionModel
from torch import nn

from robot_dift.backbone.teacher import TeacherUNet
from robot_dift.backbone.unet_maps import validate_map_names
from robot_dift.constants import UNET_MAP_NAMES
from robot_dift.distill.alignment import LambdaMode, alignment_loss, cosine_alignment_terms
from robot_dift.distill.heads import ProjectionHeads


@dataclass
class DistillConfig:
    maps: tuple[str, ...] = UNET_MAP_NAMES  # K = 11 aligned decoder maps
    map_weights: dict[str, float] = field(default_factory=dict)  # w_k, default 1
    tau_low: int = 1
    tau_high: int = 999
    lambda_0: float = 0.1
    lambda_min: float = 0.001
    decay_fraction: float = 0.5  # T_decay = floor(0.5 T)
    lambda_mode: LambdaMode = "anneal"
    head_cond_dim: int = 256
    head_blocks: int = 3

    def __post_init__(self):
        self.maps = validate_map_names(self.maps)
        if not 0 < self.tau_low <= self.tau_high:
            raise ValueError(f"need 0 < tau_low <= tau_high; got {self.tau_low=}, {self.tau_high=}")
        if self.lambda_mode not in ("anneal", "constant"):
            raise ValueError(f"{self.lambda_mode=}; allowed: 'anneal', 'constant'")
        if not 0 < self.decay_fraction <= 1:
            raise ValueError(f"{self.decay_fraction=} must be in (0, 1]")
        if self.lambda_0 < 0 or self.lambda_min < 0:
            raise ValueError(f"alignment weights must be >= 0; got {self.lambda_0=}, {self.lambda_min=}")


class ManifoldDistillation(nn.Module):
    def __init__(self, teacher_unet: UNet2DConditionModel, scheduler: DDPMScheduler, config: DistillConfig):
        super().__init__()
        self.config = config
        self.teacher = TeacherUNet(teacher_unet, scheduler, config.tau_low, config.tau_high)
        channels = self.teacher.map_channels()
        self.heads = ProjectionHeads(
            {k: channels[k] for k in config.maps},
            config.head_cond_dim,
            config.head_blocks,
            max_tau=float(scheduler.config.num_train_timesteps - 1),
        )

    @classmethod
    def from_student(
        cls, student_unet: UNet2DConditionModel, scheduler: DDPMScheduler, config: DistillConfig
    ) -> ManifoldDistillation:
        """Teacher theta_0 = a frozen copy of the Student's weights at the start of Stage I."""
        return cls(copy.deepcopy(student_unet), scheduler, config)

    def trainable_parameters(self):
        return self.heads.parameters()

    def forward(
        self,
        z0: torch.Tensor,
        text_emb: torch.Tensor,
        student_maps: Mapping[str, torch.Tensor],
        tau: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
        noise: torch.Tensor | None = None,
        raw_cos_maps: tuple[str, ...] = ("us3", "us6", "us8"),
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor], torch.Tensor]:
        """z0 (N, c, h, w) with views flattened into N; student_maps {k: (N, C_k, H_k, W_k)}.

        `tau` (N,) and the noise eps (N, c, h, w) of z_tau may be given (keyed per sample by the
        training loop); else drawn here. Returns (L_align, logs, tau): logs hold each map's
        (1 - cos) term as "align/<k>" and the raw Student-Teacher cosine (no head) as "raw_cos/<k>".
        """
        missing = [k for k in self.config.maps if k not in student_maps]
        if missing:
            raise KeyError(f"student maps lack {missing} needed for alignment")
        teacher_maps, tau = self.teacher(
            z0, text_emb, self.config.maps, tau=tau, generator=generator, noise=noise
        )
        projected = self.heads({k: student_maps[k] for k in self.config.maps}, tau)
        loss, terms = alignment_loss(projected, teacher_maps, self.config.map_weights)
        logs = {f"align/{k}": t.detach() for k, t in terms.items()}
        with torch.no_grad():
            for k in raw_cos_maps:
                if k in teacher_maps:
                    logs[f"raw_cos/{k}"] = 1.0 - cosine_alignment_terms({k: student_maps[k]}, teacher_maps)[k]
        return loss, logs, tau
