"""`robot-dift train vla`: fine-tune the VLA on the project's data, on the project's step runner.

    robot-dift train vla --tower openvla --data demos.hdf5 --out runs/vla            # tiny, LoRA
    robot-dift train vla --tower robot-dift@runs/stage1/backbone_ema --data d.hdf5 --out runs/dift-vla
    robot-dift train vla --preset paper --tower openvla --openvla /models/openvla-7b --data d --out r

The data are windows of one frame (To = H = Ta = 1) of one camera: the current image, the
instruction and the action taken, as OpenVLA trains. Actions are normalised by the data's q01 / q99
(gripper dims masked) and stored with the policy (norm_stats.json). What trains is `vla.mode`:
the projector, + LoRA on the LLM (OpenVLA's fine-tuning recipe, through peft), or + the whole LLM;
the tower is frozen (registry towers always; OpenVLA's own unless train_tower). The step runner
(train.runner) owns the clock, checkpoints, resume and the tracker; the job ends by exporting the
policy to <out>/policy, which `robot-dift eval` / `robot-dift serve` load like any other.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from robot_dift.config import Config
from robot_dift.data import open_dataset
from robot_dift.data.windows import WindowConfig, WindowedDataset, collate_windows
from robot_dift.io_utils import write_json_atomic
from robot_dift.precision import ResolvedPrecision, resolve_precision
from robot_dift.train.config import DataConfig, OptimConfig
from robot_dift.train.runner import CONFIG_FILE, RunConfig, StepRunner
from robot_dift.train.stages import global_batch_indices
from robot_dift.vla.config import VLAConfig
from robot_dift.vla.model import VLAPolicy
from robot_dift.vla.tokenizer import ActionNormalizer

SUMMARY_FILE = "train_summary.json"
POLICY_DIR = "policy"


@dataclass(frozen=True)
class VLATrainConfig(Config):
    vla: VLAConfig
    data: DataConfig
    run: RunConfig
    optim: OptimConfig = OptimConfig(batch_size=16, lr=5e-4, lr_end_factor=1.0)  # OpenVLA's LoRA recipe
    openvla_source: str | None = None  # start from openvla/openvla-7b (HF layout; vla.checkpoint)
    unnorm_key: str | None = None  # with openvla_source: unused for training (the data's stats are fitted)

    def __post_init__(self):
        if self.optim.batch_size % self.optim.grad_accum:
            raise ValueError(
                f"batch_size={self.optim.batch_size} must be divisible by grad_accum={self.optim.grad_accum}"
            )


def train_precision(cfg: VLATrainConfig) -> ResolvedPrecision:
    """`optim.mixed_precision` resolved on the device accelerate will use (robot_dift.precision)."""
    device = "cuda" if torch.cuda.is_available() else "cpu"
    return resolve_precision(
        cfg.optim.mixed_precision, device, prefer=cfg.optim.preferred_precision, what="optim.mixed_precision"
    )


class VLATrainModule(nn.Module):
    """forward = the VLA's loss on one micro-batch (the runner calls it through `step_fn`)."""

    def __init__(self, policy: VLAPolicy):
        super().__init__()
        self.policy = policy

    def forward(self, batch: dict) -> tuple[torch.Tensor, dict[str, Any]]:
        return self.policy.compute_loss(batch)


def check_action_dim(config: VLAConfig, readers, paths) -> None:
    dims = {r.action_dim for r in readers}
    if len(dims) != 1:
        raise ValueError(
            f"datasets disagree on the action dimension: {[(p, r.action_dim) for p, r in zip(paths, readers, strict=True)]}"
        )
    data_dim = dims.pop()
    if data_dim != config.action_dim:
        raise ValueError(
            f"vla.action_dim={config.action_dim} does not match the data's action dimension {data_dim} "
            f"({paths[0]}); set --action-dim {data_dim} or leave it out (the data decides)"
        )


def fit_normalizer(readers, gripper_dims) -> ActionNormalizer:
    actions = np.concatenate([r.read_actions(i) for r in readers for i in range(r.num_episodes)])
    return ActionNormalizer.from_actions(actions, gripper_dims)


def build_policy(cfg: VLATrainConfig) -> VLAPolicy:
    torch.manual_seed(cfg.run.seed)
    if cfg.openvla_source is not None:
        from robot_dift.vla.checkpoint import load_openvla  # lazy: only for users with the checkpoint

        return load_openvla(cfg.openvla_source, cfg.vla)
    return VLAPolicy(cfg.vla)


class VLATrainJob:
    def __init__(self, cfg: VLATrainConfig, accelerator=None, progress: bool = True):
        t_start = time.perf_counter()
        if cfg.run.num_threads:
            torch.set_num_threads(cfg.run.num_threads)
        from accelerate import Accelerator  # lazy: heavy dependency (accelerate)

        self.accelerator = acc = accelerator or Accelerator(
            cpu=not torch.cuda.is_available(),
            mixed_precision=train_precision(cfg).accelerate,
            log_with=None if cfg.run.tracker == "none" else cfg.run.tracker,
            project_dir=str(cfg.run.out),
        )
        world = acc.num_processes
        self.micro = cfg.optim.batch_size // (world * cfg.optim.grad_accum)
        if self.micro * world * cfg.optim.grad_accum != cfg.optim.batch_size:
            raise ValueError(
                f"batch_size={cfg.optim.batch_size} must be divisible by processes x grad_accum = "
                f"{world} x {cfg.optim.grad_accum}"
            )
        readers = [open_dataset(p) for p in cfg.data.paths]
        check_action_dim(cfg.vla, readers, cfg.data.paths)
        cams = readers[0].camera_keys
        if cfg.vla.camera not in cams:
            raise ValueError(
                f"vla.camera={cfg.vla.camera!r} is not a camera of {cfg.data.paths[0]}; it has {', '.join(cams)}"
            )
        self.cfg = cfg
        policy = build_policy(cfg)
        policy.set_normalizer(fit_normalizer(readers, cfg.vla.gripper_dims))
        policy.configure_training()
        wcfg = WindowConfig(
            n_obs_steps=1,
            horizon=1,
            n_action_steps=1,
            cameras=(cfg.vla.camera,),
            image_size=cfg.vla.image_size,
            in_memory=True,
        )
        self.dataset = torch.utils.data.ConcatDataset(
            [WindowedDataset(r, wcfg, progress=progress and acc.is_main_process) for r in readers]
        )
        module = VLATrainModule(policy).to(acc.device)
        params = [p for p in module.parameters() if p.requires_grad]
        optim = cfg.optim
        optimizer = torch.optim.AdamW(params, lr=optim.lr, weight_decay=optim.weight_decay)
        schedule = torch.optim.lr_scheduler.LinearLR(
            optimizer, 1.0, optim.lr_end_factor, total_iters=cfg.run.steps
        )
        self.module, optimizer = acc.prepare(module, optimizer)
        self.n_trainable = sum(p.numel() for p in params)
        self.runner = StepRunner(
            cfg.run,
            acc,
            self.module,
            optimizer,
            schedule,
            None,
            grad_accum=optim.grad_accum,
            grad_clip=optim.grad_clip,
            name="vla",
            config=cfg,
            progress=progress,
            t_job=t_start,
        )

    def step_fn(self, step: int, micro: int) -> tuple[torch.Tensor, dict[str, Any]]:
        acc, cfg = self.accelerator, self.cfg
        indices = global_batch_indices(step, len(self.dataset), cfg.optim.batch_size, cfg.run.seed)
        lo = (micro * acc.num_processes + acc.process_index) * self.micro
        batch = collate_windows([self.dataset[int(indices[i])] for i in range(lo, lo + self.micro)])
        return self.module(batch)

    def run(self, resume: bool = False) -> dict[str, Any]:
        acc, cfg = self.accelerator, self.cfg
        out = Path(cfg.run.out)
        if acc.is_main_process:
            out.mkdir(parents=True, exist_ok=True)
            write_json_atomic(out / CONFIG_FILE, cfg.to_dict())
        if cfg.run.tracker != "none":
            acc.init_trackers("robot_dift_vla", config={"mode": cfg.vla.mode, "tower": cfg.vla.tower.kind})
        result = self.runner.run(self.step_fn, resume=resume)
        summary = {
            "stage": "vla",
            "tower": acc.unwrap_model(self.module).policy.name,
            "mode": cfg.vla.mode,
            "trainable_parameters": self.n_trainable,
            "steps": result["steps"],
            "steps_run": result["steps_run"],
            "stopped_early": result["stopped_early"],
            "train_s": result["loop_s"],
            "total_train_s": result["totals"]["train_s"],
            "num_processes": acc.num_processes,
        }
        acc.wait_for_everyone()
        if acc.is_main_process:
            policy = acc.unwrap_model(self.module).policy.eval()
            summary["policy"] = str(policy.save_pretrained(out / POLICY_DIR))
            write_json_atomic(out / SUMMARY_FILE, summary)
        if cfg.run.tracker != "none":
            acc.end_training()
        return summary


def train_vla(
    cfg: VLATrainConfig, resume: bool = False, progress: bool = True, accelerator=None
) -> dict[str, Any]:
    """Run (or resume) a VLA fine-tuning job; returns its summary (also <out>/train_summary.json)."""
    return VLATrainJob(cfg, accelerator, progress).run(resume)
