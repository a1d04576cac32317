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
from robot_dift.config import Config, set_frozen
from robot_dift.constants import UNET_MAP_NAMES
from robot_dift.distill.alignment import (
    LambdaMode,
    alignment_loss,
    alignment_weight,
    check_lambda_mode,
    cosine_alignment_terms,
)
from robot_dift.distill.heads import ProjectionHeads
from robot_dift.rng import STREAM_TAU, STREAM_TAU_NOISE, KeyedRandom


@dataclass(frozen=True)
class DistillConfig(Config):
    maps: tuple[str, ...] = UNET_MAP_NAMES  # K aligned maps (Robot-DIFT: the 11 decoder maps)
    map_weights: dict[str, float] = field(default_factory=dict)  # w_k, default 1
    tau_low: int = 1
    tau_high: int = 999
    lambda_0: float = 0.1
    lambda_min: float = 0.001
    decay_fraction: float = 0.5  # T_decay = floor(0.5 T)
    lambda_mode: LambdaMode = (
        "anneal"  # "constant": NoAnneal; "no-align": no alignment, the Teacher never runs
    )
    head_cond_dim: int = 256
    head_blocks: int = 3

    def __post_init__(self):
        set_frozen(self, "maps", tuple(self.maps))
        set_frozen(self, "map_weights", dict(self.map_weights))
        if not self.maps or len(set(self.maps)) != len(self.maps):
            raise ValueError(f"maps={self.maps} must be non-empty and distinct")
        if not 0 < self.tau_low <= self.tau_high:
            raise ValueError(f"need 0 < tau_low <= tau_high; got {self.tau_low=}, {self.tau_high=}")
        check_lambda_mode(self.lambda_mode)
        if not 0 < self.decay_fraction <= 1:
            raise ValueError(f"{self.decay_fraction=} must be in (0, 1]")
        if self.lambda_0 < 0 or self.lambda_min < 0:
            raise ValueError(f"alignment weights must be >= 0; got {self.lambda_0=}, {self.lambda_min=}")

    @property
    def enabled(self) -> bool:
        return self.lambda_mode != "no-align"

    def weight(self, step: int, total_steps: int) -> float:
        """lambda(t) of Eq. 4 at optimiser step `step` of `total_steps`."""
        return alignment_weight(
            step, total_steps, self.lambda_0, self.lambda_min, self.decay_fraction, self.lambda_mode
        )


class ManifoldDistillation(nn.Module):
    def __init__(self, teacher_unet: UNet2DConditionModel, scheduler: DDPMScheduler, config: DistillConfig):
        super().__init__()
        self.config = config
        self.teacher = TeacherUNet(teacher_unet, scheduler, config.tau_low, config.tau_high)
        channels = self.teacher.map_channels()
        missing = [k for k in config.maps if k not in channels]
        if missing:
            raise ValueError(
                f"aligned map(s) {missing} do not exist in the Teacher; it has {', '.join(channels)}"
            )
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

    @property
    def maps(self) -> tuple[str, ...]:
        return self.config.maps

    def trainable_parameters(self):
        return self.heads.parameters()

    def align(self, features, rng: KeyedRandom) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """L_align and its logs for one Student pass (`EncoderOutput`: inputs z0, context, maps),
        with tau and eps keyed per image by `rng` (one key per image of the pass)."""
        z0 = features.inputs  # (N, c, h, w), views and frames flattened into N
        tau = rng.randint(self.config.tau_low, self.config.tau_high + 1, STREAM_TAU)  # (N,)
        eps = rng.randn(z0.shape[1:], STREAM_TAU_NOISE)  # (N, c, h, w)
        loss, logs, _ = self(z0, features.context, features.maps, tau=tau, noise=eps)
        return loss, logs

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
