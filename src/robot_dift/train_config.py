"""The training job's configuration: what to train (policy, distillation), how (optim), on what (data),
and how it runs (run). Resolved once from a preset (`robot_dift.presets.resolve_train`) or read
from a file (`robot-dift train --config cfg.json`); written next to every checkpoint.

It lives below `robot_dift.presets` (which resolves into it) and above the components it names;
`robot_dift.train.config` and `robot_dift.train.runner` (RunConfig) re-export it.

    stage1 (teacher-anchored adaptation): L = L_policy + lambda(t) L_align (Eq. 4); the encoder,
           its projection heads, the readout and the head train; the Teacher is frozen.
    stage2 (downstream policy learning): the encoder is frozen (unless it trains from scratch);
           the readout and the diffusion policy train. L = L_policy.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from robot_dift.config import Config, set_frozen
from robot_dift.distill.manifold import DistillConfig
from robot_dift.encoders import ENCODERS, get_spec
from robot_dift.policy.policy import PolicyConfig


@dataclass(frozen=True)
class RunConfig(Config):
    """How a job runs (not what it learns): clock, budget, logging, checkpoints."""

    out: str
    steps: int = 1000  # T, optimiser steps
    seed: int = 0
    log_every: int = 10
    save_every: int = 500  # checkpoint every N steps (and at the end)
    save_every_s: float | None = None  # ... and/or every N seconds of loop time
    keep_checkpoints: int = 2
    time_budget_s: float | None = None  # stop (checkpoint + export) after this much loop time
    tracker: Literal["tensorboard", "none"] = "tensorboard"
    num_threads: int | None = None  # torch intra-op threads; None: torch's default

    def __post_init__(self):
        for name in ("steps", "log_every", "save_every", "keep_checkpoints"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}={getattr(self, name)} must be >= 1")
        if self.time_budget_s is not None and self.time_budget_s < 0:
            raise ValueError(f"time_budget_s={self.time_budget_s} must be >= 0 (or None)")
        if self.save_every_s is not None and not self.save_every_s > 0:
            raise ValueError(f"save_every_s={self.save_every_s} must be > 0 (or None)")
        if self.tracker not in ("tensorboard", "none"):
            raise ValueError(f"tracker={self.tracker!r}; allowed: 'tensorboard', 'none'")
        if self.num_threads is not None and self.num_threads < 1:
            raise ValueError(f"num_threads={self.num_threads} must be >= 1 (or None)")


Stage = Literal["stage1", "stage2"]


@dataclass(frozen=True)
class OptimConfig(Config):
    batch_size: int = 32  # effective global batch (256 in the paper)
    grad_accum: int = 1  # micro-batches per optimiser step (the global batch stays batch_size)
    lr: float = 1e-4
    lr_end_factor: float = 0.1  # linear decay to lr * end_factor over T
    weight_decay: float = 0.0
    grad_clip: float = 1.0
    # bf16 autocast with fp32 weights, or not ("no"); "auto": `preferred_precision` where the device computes
    # it natively (CUDA with bf16; a CPU with AVX512-BF16 or AMX), else "no" (robot_dift.precision)
    mixed_precision: Literal["auto", "no", "bf16"] = "auto"
    # what "auto" picks where the device computes it natively: the preset's choice
    preferred_precision: Literal["no", "bf16"] = "no"
    ema_power: float = 0.75

    def __post_init__(self):
        for name in ("batch_size", "grad_accum"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}={getattr(self, name)} must be >= 1")
        if self.mixed_precision not in ("auto", "no", "bf16"):
            raise ValueError(f"mixed_precision={self.mixed_precision!r}; allowed: 'auto', 'no', 'bf16'")
        if self.preferred_precision not in ("no", "bf16"):
            raise ValueError(f"preferred_precision={self.preferred_precision!r}; allowed: 'no', 'bf16'")
        if not self.lr > 0 or not 0 < self.lr_end_factor <= 1:
            raise ValueError(
                f"need lr > 0 and 0 < lr_end_factor <= 1; got lr={self.lr}, lr_end_factor={self.lr_end_factor}"
            )
        if not self.grad_clip > 0:
            raise ValueError(f"grad_clip={self.grad_clip} must be > 0")


@dataclass(frozen=True)
class DataConfig(Config):
    paths: tuple[str, ...]  # robomimic HDF5 files and/or LeRobot v3 folders
    cameras: tuple[str, ...] | None = None  # None: the first dataset's cameras
    feature_cache: bool = True  # cache frozen parts per frame: encoder inputs (VAE latents) / frozen maps
    cache_dir: str | None = None  # default: <out>/cache
    # a frozen stochastic encoder (raw DIFT): noise draws whose maps are cached per frame; each training
    # step reads one of them per image (keyed), evaluation draws fresh noise every plan
    noise_draws: int = 4

    def __post_init__(self):
        paths = (self.paths,) if isinstance(self.paths, str) else self.paths
        set_frozen(self, "paths", tuple(str(p) for p in paths))
        if not self.paths:
            raise ValueError("no training data: give at least one dataset path")
        if self.cameras is not None:
            set_frozen(self, "cameras", tuple(self.cameras))
        if self.noise_draws < 1:
            raise ValueError(f"noise_draws={self.noise_draws} must be >= 1")


@dataclass(frozen=True)
class TrainConfig(Config):
    stage: Stage
    policy: PolicyConfig
    data: DataConfig
    run: RunConfig
    optim: OptimConfig = OptimConfig()
    distill: DistillConfig | None = None  # Stage I only; lambda_mode "no-align": no alignment

    def __post_init__(self):
        if self.stage not in ("stage1", "stage2"):
            raise ValueError(f"stage={self.stage!r}; allowed: 'stage1', 'stage2'")
        spec = get_spec(self.policy.encoder.name)
        if self.stage == "stage1":
            if not spec.stage1:
                raise ValueError(
                    f"stage1 adapts an encoder against its Teacher; {spec.name!r} has none (with a Teacher: "
                    f"{', '.join(n for n, s in ENCODERS.items() if s.stage1)})"
                )
            if self.distill is None:
                raise ValueError("stage1 needs a distill config (lambda_mode 'no-align' for no alignment)")
            if self.policy.freeze_encoder:
                raise ValueError("stage1 trains the encoder: policy.freeze_encoder must be False")
        elif self.distill is not None:
            raise ValueError("stage2 has no alignment: distill must be None")
        if spec.state_obs and not self.policy.use_state:
            raise ValueError(
                f"encoder {spec.name!r} reaches the policy through its state ({', '.join(spec.state_obs)} after "
                "the proprioception): policy.use_state must be on (a grid spec's [data] use_state = true)"
            )
        if self.optim.batch_size % self.optim.grad_accum:
            raise ValueError(
                f"batch_size={self.optim.batch_size} must be divisible by grad_accum={self.optim.grad_accum}"
            )
