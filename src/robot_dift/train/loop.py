"""The one training loop for Stage I and Stage II (paper S5.1), on accelerate.

Stage I  (teacher-anchored adaptation): L = L_policy + lambda(t) L_align (Eq. 4); the Student, the
         projection heads, S2-FPN/readout and the policy head train; the Teacher is frozen.
Stage II (downstream policy learning): the Student is frozen; S2-FPN/readout (optionally
         initialised from the Stage I export) and the diffusion policy train. L = L_policy.
The stages differ only in what is frozen and which loss terms run.

One process (CPU or GPU):
    robot-dift train stage1 --data demos.hdf5 --out runs/stage1
Two CPU processes (gloo; e.g. to check a multi-process setup):
    accelerate launch --multi_gpu --num_processes 2 -m robot_dift.cli train stage1 ...
One node, 8 GPUs, global batch 256 (32 per GPU):
    accelerate launch --multi_gpu --num_processes 8 -m robot_dift.cli train stage1 --preset paper \\
        --data droid_lerobot/ --batch-size 256 --out runs/stage1
Fewer GPUs, same global batch: add --grad-accum 2 (or 4 ...). Multi-node: accelerate launch
--num_machines N --machine_rank R --main_process_ip HOST --main_process_port PORT ... (same args).

Determinism and scale: the global batch of optimiser step t is a pure function of (seed, t), and
every random draw (tau, eps for z_tau, the policy's noise and diffusion step) is keyed by (seed, t,
sample index). So one step gives the same update however the global batch is split over
processes and accumulation steps, and `--resume` continues exactly (step, lambda(t), LR, EMA,
data order, optimiser state).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from torch import nn

from robot_dift.constants import ACTION, OBS_LATENTS, UNET_MAP_NAMES
from robot_dift.distill.alignment import alignment_weight
from robot_dift.distill.manifold import DistillConfig, ManifoldDistillation
from robot_dift.io_utils import write_json_atomic

Stage = Literal["stage1", "stage2"]


@dataclass
class TrainConfig:
    stage: Stage
    data: tuple[str, ...]  # robomimic HDF5 files and/or LeRobot v3 folders
    out: str
    preset: str = "tiny"
    encoder: Literal["robot_dift", "dp_resnet"] = "robot_dift"
    resnet_width: int = 64
    sd_source: str | None = None  # Stage I: Teacher = Student init (default: the preset's SD2.1 / tiny)
    backbone_dir: str | None = None  # Stage II: frozen exported backbone (Stage I output)
    init_fpn_from_backbone: bool = True  # Stage II: start S2-FPN from the backbone export
    clip_text_source: str | None = None
    cameras: tuple[str, ...] | None = None  # None: the first dataset's cameras
    image_size: int | None = None  # None: the preset's
    use_state: bool = False
    steps: int = 1000  # T (optimiser steps)
    batch_size: int = 32  # effective global batch (256 in the paper)
    grad_accum: int = 1
    lr: float = 1e-4
    lr_end_factor: float = 0.1  # linear decay to lr * end_factor over T
    weight_decay: float = 0.0
    grad_clip: float = 1.0
    mixed_precision: Literal["no", "bf16"] = "no"
    ema_power: float = 0.75
    seed: int = 0
    log_every: int = 10
    save_every: int = 500
    keep_checkpoints: int = 2
    feature_cache: bool = True  # cache frozen parts per frame: VAE latents (stage1), Student maps (stage2)
    cache_dir: str | None = None  # default: <out>/cache
    time_budget_s: float | None = None  # stop (checkpoint + export) after this much training-loop time
    # (one-time data preparation such as building the feature caches is not counted; it is reported)
    num_inference_steps: int | None = None
    noise_samples_per_obs: int = 1
    fpn_maps: tuple[str, ...] | None = None  # S2-FPN input maps (None: the preset's us3, us6, us8)
    readout_rope: str | None = None  # "keys" (authors') | "keys_values" | "none"; None: the preset's
    distill: DistillConfig = field(default_factory=DistillConfig)
    tracker: Literal["tensorboard", "none"] = "tensorboard"
    num_threads: int | None = None  # torch intra-op threads; None: torch's default

    def __post_init__(self):
        self.data = tuple(
            str(d) for d in ([self.data] if isinstance(self.data, (str, os.PathLike)) else self.data)
        )
        if self.stage not in ("stage1", "stage2"):
            raise ValueError(f"{self.stage=}; allowed: 'stage1', 'stage2'")
        if not self.data:
            raise ValueError("no training data: give at least one dataset path")
        if isinstance(self.distill, dict):
            self.distill = DistillConfig(**self.distill)
        if self.stage == "stage1" and self.encoder != "robot_dift":
            raise ValueError("stage1 adapts the Robot-DIFT Student; other encoders train with stage2")
        if self.stage == "stage2" and self.encoder == "robot_dift" and not self.backbone_dir:
            raise ValueError("stage2 with the Robot-DIFT encoder needs --backbone DIR (a Stage I export)")
        for name in ("steps", "batch_size", "grad_accum", "log_every", "save_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}={getattr(self, name)} must be >= 1")
        if self.mixed_precision not in ("no", "bf16"):
            raise ValueError(f"{self.mixed_precision=}; allowed: 'no', 'bf16'")
        if self.lr <= 0 or not 0 < self.lr_end_factor <= 1:
            raise ValueError(f"need lr > 0 and 0 < lr_end_factor <= 1; got {self.lr=}, {self.lr_end_factor=}")
        if self.cameras is not None:
            self.cameras = tuple(self.cameras)
        if self.fpn_maps is not None:
            self.fpn_maps = tuple(self.fpn_maps)
            bad = [m for m in self.fpn_maps if m not in UNET_MAP_NAMES]
            if bad or len(self.fpn_maps) < 1:
                raise ValueError(
                    f"fpn_maps={self.fpn_maps}: {bad or 'empty'}; allowed: {', '.join(UNET_MAP_NAMES)}"
                )
            if self.stage == "stage2" and self.backbone_dir and self.init_fpn_from_backbone:
                raise ValueError(
                    "fpn_maps changes S2-FPN's inputs, so it cannot start from the backbone's S2-FPN: "
                    "add --fresh-fpn"
                )

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


# -- keyed randomness ------------------------------------------------------------------------------


def _key(seed: int, step: int, index: int, stream: int) -> int:
    return (((seed * 1_000_003 + step) * 1_000_033 + index) * 7919 + stream) % (2**63 - 1)


def keyed_randn(
    shape: Sequence[int], seed: int, step: int, indices: Sequence[int], stream: int
) -> torch.Tensor:
    """(len(indices), *shape) standard normal; row i depends only on (seed, step, indices[i], stream)."""
    rows = [
        torch.randn(tuple(shape), generator=torch.Generator().manual_seed(_key(seed, step, i, stream)))
        for i in indices
    ]
    return torch.stack(rows)


def keyed_randint(
    low: int, high: int, seed: int, step: int, indices: Sequence[int], stream: int
) -> torch.Tensor:
    """(len(indices),) integers in [low, high); entry i depends only on (seed, step, indices[i], stream)."""
    return torch.cat(
        [
            torch.randint(
                low, high, (1,), generator=torch.Generator().manual_seed(_key(seed, step, i, stream))
            )
            for i in indices
        ]
    )


def global_batch_indices(step: int, num_samples: int, batch_size: int, seed: int) -> np.ndarray:
    """Dataset indices of optimiser step `step`'s global batch: epochs of seeded permutations, read in order."""
    start = step * batch_size
    out = []
    while len(out) < batch_size:
        epoch, offset = divmod(start + len(out), num_samples)
        perm = np.random.default_rng((seed, epoch)).permutation(num_samples)
        out.extend(perm[offset : offset + batch_size - len(out)].tolist())
    return np.asarray(out, dtype=np.int64)


# -- the trained module ------------------------------------------------------------------------------


class TrainModule(nn.Module):
    """Policy (+ Manifold Distillation in Stage I); forward = the stage's loss on one micro-batch."""

    def __init__(self, policy: nn.Module, distill: ManifoldDistillation | None, config: TrainConfig):
        super().__init__()
        self.policy, self.distill, self.config = policy, distill, config

    def forward(
        self, batch: dict, step: int, sample_ids: Sequence[int]
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        cfg, policy = self.config, self.policy
        head = policy.head
        k = head.config.noise_samples_per_obs
        ids = [i * k + j for i in sample_ids for j in range(k)]
        noise = keyed_randn((policy.horizon, policy.action_dim), cfg.seed, step, ids, stream=0)
        timesteps = keyed_randint(0, head.config.num_train_timesteps, cfg.seed, step, ids, stream=1)
        extra = self.distill.config.maps if self.distill is not None else ()
        cond, features = policy.encode_obs(batch, return_features=True, extra_maps=extra)
        actions = policy.normalize_actions(batch[ACTION].to(cond.device).float())
        loss_policy = head.loss(cond, actions, batch.get("action_is_pad"), noise=noise, timesteps=timesteps)
        logs = {"loss/policy": loss_policy.detach()}
        loss = loss_policy
        if self.distill is not None:
            z0 = features["z0"]  # (B To V, c, h, w): images ordered sample-major
            per_sample = z0.shape[0] // len(sample_ids)
            image_ids = [i * per_sample + j for i in sample_ids for j in range(per_sample)]
            tau = keyed_randint(
                cfg.distill.tau_low, cfg.distill.tau_high + 1, cfg.seed, step, image_ids, stream=2
            )
            eps = keyed_randn(z0.shape[1:], cfg.seed, step, image_ids, stream=3)
            loss_align, align_logs, _ = self.distill(
                z0, features["text_emb"], features["maps"], tau=tau, noise=eps
            )
            lam = alignment_weight(
                step,
                cfg.steps,
                cfg.distill.lambda_0,
                cfg.distill.lambda_min,
                cfg.distill.decay_fraction,
                cfg.distill.lambda_mode,
            )
            loss = loss_policy + lam * loss_align
            logs.update(align_logs)
            logs.update({"loss/align": loss_align.detach(), "lambda": torch.tensor(lam)})
        logs["loss/total"] = loss.detach()
        return loss, logs


# -- building ------------------------------------------------------------------------------------------


def _build_policy(cfg: TrainConfig, cameras: tuple[str, ...], action_dim: int, state_dim: int):
    from robot_dift.policy.head import HeadConfig
    from robot_dift.policy.policy import PolicyConfig, RobotDiftPolicy
    from robot_dift.presets import get_preset

    preset = get_preset(cfg.preset)
    head = HeadConfig(
        **{
            **asdict(preset.head),
            "noise_samples_per_obs": cfg.noise_samples_per_obs,
            **({"num_inference_steps": cfg.num_inference_steps} if cfg.num_inference_steps else {}),
        }
    )
    overrides = {}
    if cfg.fpn_maps is not None:
        overrides["fpn"] = replace(preset.fpn, maps=cfg.fpn_maps)
    elif cfg.stage == "stage2" and cfg.backbone_dir and cfg.init_fpn_from_backbone:
        overrides["fpn"] = _exported_fpn_config(cfg.backbone_dir)  # S2-FPN continues as Stage I built it
    if cfg.readout_rope is not None:
        overrides["readout"] = replace(preset.readout, rope=cfg.readout_rope)
    pcfg = PolicyConfig(
        **overrides,
        preset=cfg.preset,
        encoder=cfg.encoder,
        resnet_width=cfg.resnet_width,
        sd_source=cfg.sd_source,
        backbone_dir=cfg.backbone_dir if cfg.stage == "stage2" else None,
        clip_text_source=cfg.clip_text_source,
        camera_names=cameras,
        image_size=cfg.image_size,
        action_dim=action_dim,
        use_state=cfg.use_state,
        state_dim=state_dim if cfg.use_state else 0,
        freeze_backbone=cfg.stage == "stage2" and cfg.encoder == "robot_dift",
        init_fpn_from_backbone=cfg.init_fpn_from_backbone,
        head=head,
    )
    return RobotDiftPolicy(pcfg)


def _exported_fpn_config(backbone_dir: str):
    """The S2-FPN config stored with a Stage I export (None when the export has no S2-FPN)."""
    from robot_dift.backbone.robot_dift import BACKBONE_CONFIG
    from robot_dift.readout.s2fpn import FPNConfig

    meta_file = Path(backbone_dir) / BACKBONE_CONFIG
    if not meta_file.is_file():
        raise FileNotFoundError(
            f"{backbone_dir} is not an exported Robot-DIFT backbone: no {BACKBONE_CONFIG}"
        )
    fpn = json.loads(meta_file.read_text()).get("fpn")
    return FPNConfig(**fpn) if fpn else None


def build_train_module(cfg: TrainConfig, readers) -> tuple[TrainModule, tuple[str, ...]]:
    """The stage's policy (+ Manifold Distillation in Stage I), normalised on the readers' data.

    Returns (module, cameras). Randomly initialised parts (S2-FPN, readout, head, g_phi) depend on
    cfg.seed only.
    """
    cameras = tuple(cfg.cameras or readers[0].camera_keys)
    action_dims = {r.action_dim for r in readers}
    if len(action_dims) != 1:
        raise ValueError(
            f"datasets disagree on the action dimension: {[(p, r.action_dim) for p, r in zip(cfg.data, readers, strict=True)]}"
        )
    torch.manual_seed(cfg.seed)
    policy = _build_policy(cfg, cameras, action_dims.pop(), readers[0].state_dim or 0)
    policy.set_normalization(*_normalization(readers, cfg.use_state))
    distill = None
    if cfg.stage == "stage1":
        distill = ManifoldDistillation.from_student(
            policy.backbone.student.unet, policy.backbone.scheduler, cfg.distill
        )
    return TrainModule(policy, distill, cfg), cameras


def _datasets(cfg: TrainConfig, policy, readers, cameras, accelerator, progress: bool):
    """Windowed datasets over every reader, with the frozen parts cached per frame.

    Stage I (Robot-DIFT): VAE latents are cached (the VAE is frozen in every stage), keyed by
    the VAE's weights and the image size. Stage II with a frozen Student: the Student's maps
    themselves are cached (keyed by the whole frozen backbone), so a training step runs only
    S2-FPN, the readout and the head. Returns (dataset, what was cached: "none"|"latents"|"student_maps").
    """
    from robot_dift.constants import OBS_FEATURES
    from robot_dift.data.cache import FrameFeatureCache, model_fingerprint
    from robot_dift.data.windows import WindowConfig, WindowedDataset, resize_frames

    size = policy.image_size
    mode = "none"
    if cfg.encoder == "robot_dift" and cfg.feature_cache:
        mode = "student_maps" if cfg.stage == "stage2" else "latents"
    wcfg = WindowConfig(
        n_obs_steps=policy.n_obs_steps,
        horizon=policy.horizon,
        n_action_steps=policy.n_action_steps,
        cameras=cameras,
        image_size=None if mode != "none" else size,
        use_state=cfg.use_state,
        in_memory=True,
    )
    cache_root = Path(cfg.cache_dir or Path(cfg.out) / "cache")
    datasets = []
    for reader in readers:
        cache, key = None, OBS_LATENTS
        if mode == "latents":
            cache = FrameFeatureCache(
                cache_root,
                reader.fingerprint,
                model_fingerprint(policy.backbone.latents),
                {"image_size": size, "latent": "vae mode * scaling_factor"},
            )

            def encode(frames: np.ndarray) -> torch.Tensor:  # (n, h, w, 3) uint8 as read
                return policy.encode_latents(resize_frames(frames, (size, size))).cpu()  # (n, c, h', w')

        elif mode == "student_maps":
            maps = policy.fpn.config.maps
            cache = FrameFeatureCache(
                cache_root,
                reader.fingerprint,
                model_fingerprint(policy.backbone),
                {"image_size": size, "maps": list(maps), "text": "instruction"},
            )
            key = OBS_FEATURES
        if cache is not None:
            if accelerator.is_main_process:
                if mode == "student_maps":
                    _build_student_cache(cache, reader, policy, cameras, size, progress)
                else:
                    cache.build(reader, encode, cameras, batch_size=64, progress=progress)
            accelerator.wait_for_everyone()
        datasets.append(
            WindowedDataset(reader, wcfg, feature_cache=cache, progress=progress, feature_key=key)
        )
    return torch.utils.data.ConcatDataset(datasets), mode


@torch.no_grad()
def _build_student_cache(cache, reader, policy, cameras, size: int, progress: bool) -> None:
    """Frozen Student maps per frame, conditioned on each episode's own instruction."""
    from robot_dift.data.windows import resize_frames
    from robot_dift.policy.policy import preprocess_images

    maps = policy.fpn.config.maps
    for episode in range(reader.num_episodes):
        caption = reader.instruction(episode)

        def encode(frames: np.ndarray, caption: str = caption) -> dict[str, torch.Tensor]:
            x = preprocess_images(resize_frames(frames, (size, size)), size)  # (n, 3, S, S) in [0, 1]
            out = policy.backbone(x.to(policy.device), [caption] * len(x), maps=maps)
            return {k: v.cpu() for k, v in out.items()}

        cache.build(
            reader, encode, cameras, batch_size=64, progress=progress and episode == 0, episodes=[episode]
        )


def _normalization(readers, use_state: bool):
    from robot_dift.data.stats import dataset_stats

    stats = [dataset_stats(r) for r in readers]
    a_min = np.min([s["action"].min for s in stats], axis=0)
    a_max = np.max([s["action"].max for s in stats], axis=0)
    if use_state:
        return (
            a_min,
            a_max,
            np.min([s["state"].min for s in stats], axis=0),
            np.max([s["state"].max for s in stats], 0),
        )
    return a_min, a_max, None, None


# -- checkpoints -----------------------------------------------------------------------------------------


def _checkpoint_dirs(out: Path) -> list[Path]:
    root = out / "checkpoints"
    if not root.is_dir():
        return []
    return sorted(
        (p for p in root.iterdir() if p.name.startswith("step_") and (p / "train_state.json").is_file()),
        key=lambda p: int(p.name.split("_")[1]),
    )


def _save_checkpoint(accelerator, out: Path, step: int, state: dict, cfg: TrainConfig) -> None:
    """Every process writes its part (accelerate saves per-rank RNG states) into a temporary folder,
    which the main process renames into place: a crash mid-save never leaves a partial checkpoint."""
    path = out / "checkpoints" / f"step_{step:08d}"
    tmp = path.with_name(f".{path.name}.tmp")
    if accelerator.is_main_process:
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
    accelerator.wait_for_everyone()
    accelerator.save_state(str(tmp), safe_serialization=True)
    accelerator.wait_for_everyone()
    if accelerator.is_main_process:
        write_json_atomic(tmp / "train_state.json", state)
        write_json_atomic(tmp / "train_config.json", cfg.to_dict())
        shutil.rmtree(path, ignore_errors=True)
        os.replace(tmp, path)
        for old in _checkpoint_dirs(out)[: -cfg.keep_checkpoints]:
            shutil.rmtree(old, ignore_errors=True)
    accelerator.wait_for_everyone()


# -- the loop --------------------------------------------------------------------------------------------


def train(cfg: TrainConfig, resume: bool = False, progress: bool = True, accelerator=None) -> dict:
    """Run (or resume) a stage; returns a summary dict (also written to <out>/train_summary.json)."""
    from accelerate import Accelerator, DistributedDataParallelKwargs
    from tqdm.auto import tqdm

    from robot_dift.data import open_dataset
    from robot_dift.data.windows import collate_windows
    from robot_dift.policy.ema import make_ema

    t_start = time.perf_counter()
    out = Path(cfg.out)
    if cfg.num_threads:
        torch.set_num_threads(cfg.num_threads)
    if accelerator is None:
        accelerator = Accelerator(
            cpu=not torch.cuda.is_available(),  # lets a CPU-only `accelerate launch` form a gloo group
            mixed_precision=cfg.mixed_precision,
            log_with=None if cfg.tracker == "none" else cfg.tracker,
            project_dir=str(out),
            kwargs_handlers=[DistributedDataParallelKwargs(find_unused_parameters=True)],
        )
    world = accelerator.num_processes
    micro = cfg.batch_size // (world * cfg.grad_accum)
    if micro * world * cfg.grad_accum != cfg.batch_size:
        raise ValueError(
            f"batch_size={cfg.batch_size} must be divisible by processes x grad_accum = "
            f"{world} x {cfg.grad_accum}"
        )
    readers = [open_dataset(p) for p in cfg.data]
    module, cameras = build_train_module(cfg, readers)
    module = module.to(accelerator.device)
    t_data = time.perf_counter()
    dataset, cached = _datasets(
        cfg, module.policy, readers, cameras, accelerator, progress and accelerator.is_main_process
    )
    data_time = time.perf_counter() - t_data

    params = [p for p in module.parameters() if p.requires_grad]
    optimizer = torch.optim.Adam(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    lr_schedule = torch.optim.lr_scheduler.LinearLR(optimizer, 1.0, cfg.lr_end_factor, total_iters=cfg.steps)
    ema = make_ema(params, power=cfg.ema_power)
    module, optimizer = accelerator.prepare(module, optimizer)
    accelerator.register_for_checkpointing(lr_schedule, ema)

    step, skipped = 0, 0
    checkpoints = _checkpoint_dirs(out)
    if resume and checkpoints:
        latest = checkpoints[-1]
        accelerator.load_state(str(latest))
        state = json.loads((latest / "train_state.json").read_text())
        step, skipped = int(state["step"]), int(state["skipped_steps"])
        accelerator.print(f"resumed from {latest} at step {step}")
    elif not resume and checkpoints:
        raise FileExistsError(
            f"{out} already has checkpoints ({checkpoints[-1].name}); pass --resume to continue "
            "or choose another --out"
        )
    if accelerator.is_main_process:
        out.mkdir(parents=True, exist_ok=True)
        write_json_atomic(out / "train_config.json", cfg.to_dict())
    if cfg.tracker != "none":
        flat = {
            k: (v if isinstance(v, (int, float, str, bool)) else json.dumps(v, default=str))
            for k, v in cfg.to_dict().items()
        }
        accelerator.init_trackers(f"robot_dift_{cfg.stage}", config=flat)

    metrics_path = out / "metrics.jsonl"
    trainable = params  # the same tensors inside the (possibly DDP-wrapped) module
    bar = tqdm(
        total=cfg.steps,
        initial=step,
        desc=f"{cfg.stage}",
        unit="step",
        disable=not (progress and accelerator.is_main_process),
    )
    module.train()
    t_loop, steps_run, stopped_early = time.perf_counter(), 0, False
    while step < cfg.steps:
        indices = global_batch_indices(step, len(dataset), cfg.batch_size, cfg.seed)
        logs_acc: dict[str, float] = {}
        for a in range(cfg.grad_accum):
            lo = (a * world + accelerator.process_index) * micro
            chunk = range(lo, lo + micro)  # positions within the global batch: the randomness keys
            batch = collate_windows([dataset[int(indices[i])] for i in chunk])
            sync = a == cfg.grad_accum - 1
            ctx = accelerator.no_sync(module) if not sync and world > 1 else contextlib.nullcontext()
            with ctx, accelerator.autocast():
                loss, logs = module(batch, step, list(chunk))
                accelerator.backward(loss / cfg.grad_accum)
            for k, v in logs.items():
                logs_acc[k] = logs_acc.get(k, 0.0) + float(v) / cfg.grad_accum
        grad_norm = accelerator.clip_grad_norm_(params, cfg.grad_clip)
        grad_norm = float(grad_norm) if grad_norm is not None else float("nan")
        if math.isfinite(grad_norm):
            optimizer.step()
            ema.step(trainable)
        else:
            skipped += 1  # non-finite loss or gradient: the step is skipped (and counted)
        optimizer.zero_grad(set_to_none=True)
        lr_schedule.step()
        step += 1
        steps_run += 1
        bar.update(1)
        budget_hit = cfg.time_budget_s is not None and time.perf_counter() - t_loop > cfg.time_budget_s
        budget_hit = bool(
            accelerator.reduce(torch.tensor(float(budget_hit), device=accelerator.device), "max")
        )
        if step % cfg.log_every == 0 or step == cfg.steps or budget_hit:
            logs_acc.update(grad_norm=grad_norm, lr=lr_schedule.get_last_lr()[0], skipped_steps=skipped)
            logs_acc = {
                k: float(accelerator.reduce(torch.tensor(float(v), device=accelerator.device), "mean"))
                for k, v in logs_acc.items()
            }
            bar.set_postfix(loss=f"{logs_acc['loss/total']:.4f}")
            if cfg.tracker != "none":
                accelerator.log(logs_acc, step=step)
            if accelerator.is_main_process:
                with open(metrics_path, "a") as f:
                    f.write(
                        json.dumps({"step": step, "wall_s": time.perf_counter() - t_start, **logs_acc}) + "\n"
                    )
        if step % cfg.save_every == 0 or step == cfg.steps or budget_hit:
            _save_checkpoint(accelerator, out, step, {"step": step, "skipped_steps": skipped}, cfg)
        if budget_hit and step < cfg.steps:
            stopped_early = True
            accelerator.print(f"time budget {cfg.time_budget_s} s reached at step {step}/{cfg.steps}")
            break
    bar.close()
    loop_time = time.perf_counter() - t_loop
    summary = {
        "stage": cfg.stage,
        "steps": step,
        "steps_run": steps_run,
        "skipped_steps": skipped,
        "stopped_early": stopped_early,
        "feature_cache": cached,
        "data_prep_s": data_time,
        "train_s": loop_time,
        "samples_per_s": steps_run * cfg.batch_size / max(loop_time, 1e-9),
        "num_processes": world,
    }
    accelerator.wait_for_everyone()
    if accelerator.is_main_process:
        summary.update(_export(accelerator.unwrap_model(module), ema, trainable, cfg, out))
        write_json_atomic(out / "train_summary.json", summary)
    if cfg.tracker != "none":
        accelerator.end_training()
    return summary


def _export(module: TrainModule, ema, trainable, cfg: TrainConfig, out: Path) -> dict[str, str]:
    """Stage I: the deployable backbone (raw and EMA) + the EMA policy; Stage II: the EMA policy (+ raw)."""
    policy = module.policy.eval()
    paths = {}
    if cfg.stage == "stage1":
        policy.save_backbone(out / "backbone")
        paths["backbone"] = str(out / "backbone")
    else:
        policy.save_pretrained(out / "policy_raw")
    ema.store(trainable)
    ema.copy_to(trainable)
    try:
        if cfg.stage == "stage1":
            policy.save_backbone(out / "backbone_ema")
            paths["backbone_ema"] = str(out / "backbone_ema")
        policy.save_pretrained(out / "policy")
        paths["policy"] = str(out / "policy")
    finally:
        ema.restore(trainable)
    return paths
