"""`pretrain_encoder`: a small ViT pretrained on simulator frames, the CPU stand-in for DINOv2.

Pretrained DINOv2 / CLIP weights cannot be had on the machines this project is developed on, so
the ViT rows of the comparison grid need their own: a small transformers `Dinov2Model` trained by
a self-supervised objective (`--objective dino`: `teacher.dino`) on the same frames and within the
same time budget as the tiny diffusion teacher. It is no evidence of DINOv2's semantics; it lets
the comparison's wiring and relative behaviour be exercised on a CPU.

    0. frames      `teacher.frames` (datasets + random layouts), cached in `<out>.partial/frames.npz`
    1. horizon     the steps the schedules run over: `steps`, else what the time budget allows at
                   the speed of a few calibration steps (written to `<out>.partial/horizon.json`,
                   so a resume keeps it)
    2. train       the objective on the step runner (`<out>.partial/<objective>/`), held-out loss
                   every `eval_every` steps (`teacher.phase.HeldOut`: fixed keyed views of
                   `eval_frames` held-out frames, teacher and student as they are at that step; from
                   step 0, the random start, to the last; `--held-out-every`)
    3. evaluate    held-out loss; collapse checks (teacher entropies, std and effective rank of the
                   L2-normalised CLS features); k-NN caption accuracy of the CLS features, against
                   the random-weight start and raw pixels
    4. export      `<out>/`: a `Dinov2Model.save_pretrained` folder + preprocessor_config.json +
                   encoder.json (registry name `dinov2`) + pretrain_report.json + held_out_curve.png,
                   written atomically

    build_encoder(ViTConfig(name="dinov2", source="dino/", input_size=64))   # loads it
    robot-dift train stage1 --encoder robot-dino --encoder-source dino/      # Robot-DINO starts from it
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import torch
import torch.nn.functional as F

from robot_dift.config import Config, set_frozen
from robot_dift.encoders.base import write_encoder_json
from robot_dift.encoders.registry import TINY_DINO, standin_encoder
from robot_dift.encoders.vit import DINOV2, ViTConfig, ViTEncoder
from robot_dift.io_utils import write_json_atomic
from robot_dift.sim.random_layouts import DEFAULT_RANDOM_LAYOUT_TASKS, check_random_layout_tasks
from robot_dift.teacher.dino import DinoConfig, DinoObjective, lr_warmup_cosine
from robot_dift.teacher.frames import FrameSet
from robot_dift.teacher.phase import HeldOut, PhaseResult, global_batch_indices, run_phase
from robot_dift.teacher.report import HELD_OUT_PNG, CurvePanel, save_curves_png
from robot_dift.teacher.standin import StandInRun, standin_config
from robot_dift.teacher.workdir import (
    TimeBudget,
    dataset_fingerprint,
)

Objective = Literal["dino"]
OBJECTIVES: dict[str, type] = {"dino": DinoObjective}  # name -> objective class (one file each)
REPORT_FILE = "pretrain_report.json"
REPORT_KIND = "encoder-stand-in"
HORIZON_FILE = "horizon.json"
CALIBRATION_STEPS = 2  # timed steps (after one untimed) that measure the speed for the horizon
HORIZON_MARGIN = 0.75  # the horizon's share of the steps the calibrated speed affords
CONTENT_FIELDS = (
    "objective",
    "image_size",
    "val_fraction",
    "frame_stride",
    "random_layout_frames",
    "random_layout_tasks",
    "random_layout_cameras",
    "seed",
    "arch",
    "dino",
)


def tiny_dino_arch() -> dict[str, Any]:
    """The registry's CPU-scale DINO architecture (`TINY_DINO`: hidden 32, 12 layers, 2 heads, 8 px
    patches), so that `dinov2` / `robot-dino` at the tiny preset get the architecture they expect."""

    return dict(TINY_DINO)


@dataclass(frozen=True)
class EncoderPretrainConfig(Config):
    """Everything that decides a pretrained stand-in encoder (written into its report)."""

    objective: Objective = "dino"
    image_size: int = 64  # frames and global crops; the export's input_size
    steps: int | None = None  # optimiser steps the schedules run over; None: what the time budget allows
    batch_size: int = 32  # images per step (each gives 2 global + n_local views)
    lr: float = 2e-4  # peak AdamW LR, after a linear warmup; cosine to lr * min_lr_ratio (docs/teacher.md)
    min_lr_ratio: float = 0.01
    warmup_fraction: float = 0.1  # of the steps (DINO: 10 of 100 epochs)
    weight_decay: float = 0.04
    grad_clip: float = 3.0
    arch: dict[str, Any] = field(default_factory=lambda: tiny_dino_arch())  # Dinov2Config fields
    dino: DinoConfig = field(default_factory=DinoConfig)
    val_fraction: float = 0.1
    frame_stride: int = 1
    random_layout_frames: int = 0
    random_layout_tasks: tuple[str, ...] = DEFAULT_RANDOM_LAYOUT_TASKS
    random_layout_cameras: tuple[str, ...] | None = None
    seed: int = 0
    time_budget_s: float | None = None  # whole run: data, training, evaluation, export
    checkpoint_every_s: float = 60.0
    eval_every: int = 50  # held-out loss every N steps (and at the end)
    eval_frames: int = 64  # held-out frames of the held-out loss
    knn_k: int = 10
    knn_train_frames: int = 2000  # training frames (a seeded subset) the k-NN probe looks up
    keep_checkpoints: bool = False

    def __post_init__(self):
        set_frozen(self, "random_layout_tasks", tuple(self.random_layout_tasks))
        if self.random_layout_cameras is not None:
            set_frozen(self, "random_layout_cameras", tuple(self.random_layout_cameras))
        set_frozen(self, "arch", dict(self.arch))
        if self.objective not in OBJECTIVES:
            raise ValueError(f"objective={self.objective!r}; allowed: {tuple(OBJECTIVES)}")
        patch = int(self.arch.get("patch_size", 14))
        crops = self.dino.crops
        if crops.global_size != self.image_size:
            raise ValueError(f"dino.crops.global_size={crops.global_size} must equal {self.image_size=}")
        for side in (self.image_size, crops.local_size):
            if side % patch:
                raise ValueError(f"crop side {side} px must be a multiple of the patch size {patch}")
        if self.steps is not None and self.steps < 1:
            raise ValueError(
                f"steps must be >= 1 (or None: as many as the time budget allows), got {self.steps=}"
            )
        for name in ("batch_size", "frame_stride", "eval_every", "eval_frames", "knn_k", "knn_train_frames"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {name}={getattr(self, name)}")
        for name in ("lr", "grad_clip", "checkpoint_every_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {name}={getattr(self, name)}")
        if not 0 <= self.min_lr_ratio <= 1 or not 0 <= self.warmup_fraction < 1:
            raise ValueError(
                f"need 0 <= min_lr_ratio <= 1 and 0 <= warmup_fraction < 1, got {self.min_lr_ratio=}, {self.warmup_fraction=}"
            )
        if self.weight_decay < 0 or self.random_layout_frames < 0:
            raise ValueError(
                f"weight_decay and random_layout_frames must be >= 0, got {self.weight_decay=}, {self.random_layout_frames=}"
            )
        if not 0.0 < self.val_fraction < 1.0:
            raise ValueError(
                f"val_fraction must be in (0, 1) (the report needs held-out frames), got {self.val_fraction=}"
            )
        if self.time_budget_s is not None and not self.time_budget_s > 0:
            raise ValueError(f"time_budget_s must be > 0 seconds (or None), got {self.time_budget_s=}")
        if self.random_layout_frames:
            check_random_layout_tasks(self.random_layout_tasks)


def build_backbone(config: EncoderPretrainConfig, seed: int):
    """The ViT with random weights (seeded; the caller's RNG state is left untouched)."""
    from transformers import Dinov2Config, Dinov2Model  # lazy: heavy dependency (transformers)

    arch = {"image_size": config.image_size, "drop_path_rate": 0.0, **config.arch}
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return Dinov2Model._from_config(Dinov2Config(**arch), attn_implementation="sdpa")


def build_objective(objective_class, config: EncoderPretrainConfig, steps: int, normalize):
    """The objective around a fresh backbone; every weight (backbone, heads) seeded by `config.seed`."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(config.seed)
        return objective_class(
            build_backbone(config, config.seed), config.dino, steps, config.seed, normalize
        )


def _normalizer():
    mean = torch.tensor(DINOV2.mean, dtype=torch.float32).view(1, 3, 1, 1)
    std = torch.tensor(DINOV2.std, dtype=torch.float32).view(1, 3, 1, 1)
    return (lambda x: (x - mean.to(x.device)) / std.to(x.device)), DINOV2.mean, DINOV2.std


# -- evaluation --------------------------------------------------------------------------------


@torch.no_grad()
def cls_features(backbone, images: torch.Tensor, normalize, batch_size: int = 128) -> torch.Tensor:
    """(N, C) CLS tokens (after the final norm) of uint8 frames (N, 3, S, S)."""
    backbone.eval()
    out = [
        backbone(pixel_values=normalize(images[i : i + batch_size].float() / 255.0)).pooler_output
        for i in range(0, len(images), batch_size)
    ]
    return torch.cat(out).float()


def feature_spread(features: torch.Tensor) -> dict[str, float]:
    """Collapse checks of (N, C) features: std of the L2-normalised features per dimension, times
    sqrt(C) (~1 for well-spread features, 0 when collapsed; SimSiam, Chen & He 2021, Sec. 4.1), and
    the effective rank exp(H(sigma / sum sigma)) of the centred features (Roy & Vetterli 2007)."""
    z = F.normalize(features.float(), dim=1)
    std = float(z.std(0).mean()) * math.sqrt(z.shape[1])
    s = torch.linalg.svdvals(z - z.mean(0))
    p = s / s.sum().clamp(min=1e-12)
    rank = float(torch.exp(-(p * p.clamp(min=1e-12).log()).sum()))
    return {
        "normalized_std_x_sqrt_dim": round(std, 4),
        "effective_rank": round(rank, 2),
        "dim": int(z.shape[1]),
    }


def knn_accuracy(
    train: torch.Tensor, train_y: torch.Tensor, test: torch.Tensor, test_y: torch.Tensor, k: int
) -> float:
    """Cosine k-NN (majority vote, ties to the nearest) accuracy of test labels."""
    a, b = F.normalize(train.float(), dim=1), F.normalize(test.float(), dim=1)
    k = min(k, len(a))
    idx = (b @ a.T).topk(k, dim=1).indices  # (n_test, k), nearest first
    votes = train_y[idx]  # (n_test, k)
    n_classes = int(max(train_y.max(), test_y.max())) + 1
    counts = F.one_hot(votes, n_classes).float().sum(1) + F.one_hot(votes[:, 0], n_classes) * 0.5
    return float((counts.argmax(1) == test_y).float().mean())


def evaluate_encoder(
    objective, frame_set: FrameSet, config: EncoderPretrainConfig, normalize
) -> dict[str, Any]:
    """Held-out loss, collapse checks and k-NN caption accuracy of the exported backbone, next to the
    random-weight backbone it started from and to 16 x 16 raw pixels."""
    train_frames, train_caps = frame_set.split(val=False)
    val_frames, val_caps = frame_set.split(val=True)
    gen = torch.Generator().manual_seed(config.seed + 2)
    pick = torch.randperm(len(train_frames), generator=gen)[: config.knn_train_frames]
    train_frames, train_caps = train_frames[pick], train_caps[pick]
    exported, start = objective.export_backbone(), build_backbone(config, config.seed)
    pixels = lambda x: F.adaptive_avg_pool2d(x.float() / 255.0, 16).flatten(1)  # noqa: E731
    features = {
        "trained": (
            cls_features(exported, train_frames, normalize),
            cls_features(exported, val_frames, normalize),
        ),
        "random_init": (
            cls_features(start, train_frames, normalize),
            cls_features(start, val_frames, normalize),
        ),
        "pixels_16x16": (pixels(train_frames), pixels(val_frames)),
    }
    knn = {
        name: round(knn_accuracy(tr, train_caps, va, val_caps, config.knn_k), 4)
        for name, (tr, va) in features.items()
    }
    return {
        "collapse": {name: feature_spread(va) for name, (_, va) in features.items() if name != "pixels_16x16"},
        "knn_caption_accuracy": {**knn, "k": config.knn_k, "classes": len(frame_set.captions),
                                 "chance": round(float(torch.bincount(val_caps).max()) / len(val_caps), 4)},
    }  # fmt: skip


# -- the command -------------------------------------------------------------------------------


def is_encoder_stand_in(path: Path) -> bool:
    try:
        return json.loads((path / REPORT_FILE).read_text()).get("kind") == REPORT_KIND
    except (OSError, ValueError):
        return False


def encoder_manifest(config: EncoderPretrainConfig, datasets: Sequence[str | os.PathLike]) -> dict:
    content = config.to_dict()
    content = {k: content[k] for k in CONTENT_FIELDS}
    if not config.random_layout_frames:
        content["random_layout_tasks"] = content["random_layout_cameras"] = None
    return {"content": content, "datasets": [dataset_fingerprint(p) for p in datasets]}


def calibrate_step_s(
    objective_class, config: EncoderPretrainConfig, frames: torch.Tensor, normalize
) -> float:
    """Seconds per training step, from CALIBRATION_STEPS timed steps (after one untimed) on a
    throwaway copy of the model."""
    objective = build_objective(objective_class, config, 100, normalize)
    params = [p for p in objective.model.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=config.lr)
    times = []
    for step in range(1 + CALIBRATION_STEPS):
        t = time.perf_counter()
        idx = torch.from_numpy(global_batch_indices(step, len(frames), config.batch_size, config.seed + 99))
        loss, _ = objective.batch_loss(frames[idx].float() / 255.0, step, range(config.batch_size))
        loss.backward()
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        objective.ema.step(params)
        times.append(time.perf_counter() - t)
    return float(sorted(times[1:])[len(times[1:]) // 2])


def _horizon(
    config: EncoderPretrainConfig, objective_class, normalize, horizon_path: Path, end: float | None,
    train_frames, n_val: int, n_eval_images: int,
) -> tuple[int, float | None, float]:  # fmt: skip
    """The run's length in steps (given, kept from the run being resumed, or what the budget allows at
    the measured speed), the calibrated seconds per step (None unless measured), and the final
    evaluation's cost in steps (reserved at the end of a budget)."""
    probe = build_objective(objective_class, config, 1, normalize)
    per_step = probe.image_forwards_per_step(config.batch_size)
    n_eval = n_eval_images / (3 * config.batch_size)  # a held-out loss in steps (forward only, ~1/3)
    n_final = (2 * (min(len(train_frames), config.knn_train_frames) + n_val)) / per_step + n_eval
    del probe
    if config.steps is not None:
        return config.steps, None, n_final
    if horizon_path.is_file():
        return int(json.loads(horizon_path.read_text())["steps"]), None, n_final
    step_s = calibrate_step_s(objective_class, config, train_frames, normalize)
    affordable = TimeBudget.left(end) / step_s - n_final
    # 0.75: a margin for the machine's load changing (a short calibration read 0.33 s/step where
    # the 420 s run then averaged 0.47); a budget stop leaves the schedules unfinished
    steps = max(1, int(HORIZON_MARGIN * affordable / (1 + n_eval / config.eval_every)))
    write_json_atomic(horizon_path, {"steps": steps, "calibrated_step_s": step_s})
    return steps, step_s, n_final


def pretrain_encoder(
    datasets: Sequence[str | os.PathLike],
    out_dir: str | os.PathLike,
    config: EncoderPretrainConfig | None = None,
    *,
    progress: bool = True,
    resume: bool = True,
    overwrite: bool = False,
    **overrides,
) -> Path:
    """Pretrain a stand-in ViT encoder on the datasets' frames; returns `out_dir` (a `dinov2` folder).

    `overrides` are EncoderPretrainConfig fields (objective="dino", steps=..., time_budget_s=...,
    random_layout_frames=...). An existing `out_dir` is only replaced with `overwrite=True`, or
    when `<out_dir>.partial/` holds a run being resumed."""
    config = standin_config(EncoderPretrainConfig, config, overrides, "pretrain_encoder")
    if config.steps is None and config.time_budget_s is None:
        raise ValueError(
            "give steps or time_budget_s (--steps / --time-budget): the schedules need the run's length"
        )
    run = StandInRun.start(
        config, datasets, out_dir, encoder_manifest, what="stand-in encoder", is_done=is_encoder_stand_in,
        resume=resume, overwrite=overwrite, progress=progress,
    )  # fmt: skip
    objective_class = OBJECTIVES[config.objective]
    normalize, mean, std = _normalizer()

    frame_set = run.frames()
    train_frames, _ = frame_set.split(val=False)
    val_frames, _ = frame_set.split(val=True)
    eval_idx = torch.randperm(len(val_frames), generator=torch.Generator().manual_seed(config.seed + 1))
    eval_images = val_frames[eval_idx[: config.eval_frames]].float() / 255.0  # (n, 3, S, S)

    # the horizon: given, kept from the run being resumed, or what the budget allows at the measured speed
    end = run.deadline()
    with run.phase("calibrate"):
        steps, step_s, n_final = _horizon(
            config, objective_class, normalize, run.work / HORIZON_FILE, end, train_frames, len(val_frames),
            len(eval_images),
        )  # fmt: skip

    t = time.monotonic()
    objective = build_objective(objective_class, config, steps, normalize)
    warmup = int(round(config.warmup_fraction * steps))
    n = len(train_frames)

    def step_fn(step: int, acc) -> tuple[torch.Tensor, dict[str, Any]]:
        idx = torch.from_numpy(global_batch_indices(step, n, config.batch_size, config.seed))
        images = train_frames[idx].to(acc.device).float() / 255.0  # (B, 3, S, S) in [0, 1]
        return objective.batch_loss(images, step, range(config.batch_size))

    device = lambda: next(objective.model.parameters()).device  # noqa: E731
    held_out = HeldOut(lambda: {"loss": objective.held_out_loss(eval_images.to(device()))}, config.eval_every)

    result: PhaseResult = run_phase(
        config.objective, run.work / config.objective, objective.model, step_fn, steps=steps, lr=config.lr,
        lr_lambda=lambda s: lr_warmup_cosine(s, steps, warmup, config.min_lr_ratio), seed=config.seed,
        weight_decay=config.weight_decay, decay_1d=False, grad_clip=config.grad_clip, budget_s=TimeBudget.left(end),
        reserve_steps=n_final, ema=objective.ema, extra_state={"steps": steps},
        save_every_s=config.checkpoint_every_s, config=config, progress=progress, held_out=held_out,
    )  # fmt: skip
    run.wall["train"] = time.monotonic() - t

    t = time.monotonic()
    held_out_curve = result.held_out_curve(["loss"], digits=5)  # [step, loss], step 0 to the last
    evaluation = evaluate_encoder(objective, frame_set, config, normalize)
    last = result.rows[-1] if result.rows else {}
    run.wall["eval"] = time.monotonic() - t

    backbone = objective.export_backbone()
    report = {
        "kind": REPORT_KIND,
        "objective": config.objective,
        "note": "a CPU stand-in trained on simulator frames: no evidence of DINOv2's semantics",
        "out_dir": str(run.out_dir.resolve()),
        "encoder": {"registry_name": standin_encoder(config.objective), "input_size": config.image_size, "exported": "teacher (EMA) backbone",
                    "arch": dict(backbone.config.to_diff_dict()), "params": int(sum(p.numel() for p in backbone.parameters()))},
        "data": {"train_frames": int((~frame_set.is_val).sum()), "held_out_frames": int(frame_set.is_val.sum()),
                 "image_size": config.image_size, "captions": len(frame_set.captions), "sources": frame_set.sources},
        "train": {
            **result.summary({"loss": "loss/total", "teacher_entropy": "teacher_entropy",
                              "teacher_mean_entropy": "teacher_mean_entropy"}),
            "horizon_steps": steps, "calibrated_step_s": step_s, "batch_size": config.batch_size,
            "final_teacher_temp": last.get("teacher_temp"), "final_momentum": last.get("momentum"),
        },
        "held_out": {
            "frames": len(eval_images),
            "every": config.eval_every,
            "loss_curve": held_out_curve,
            "loss_start": held_out_curve[0][1],
            "loss_end": held_out_curve[-1][1],
            "uniform_prediction_loss": round(math.log(config.dino.out_dim), 4),  # H(P_t, uniform) = log K
            **evaluation,
        },
        "config": config.to_dict(),
        "torch_threads": torch.get_num_threads(),
        "wall_time_s": {},
    }  # fmt: skip

    export_config = ViTConfig(
        name=standin_encoder(config.objective), input_size=config.image_size, source=None
    )
    with run.export(report, REPORT_FILE) as tmp:
        ViTEncoder(backbone, export_config, mean, std).save_weights(tmp)
        write_encoder_json(tmp, export_config)
        save_curves_png(
            tmp / HELD_OUT_PNG, [held_out_panel(report)],
            f"{config.objective} stand-in: held-out loss every {config.eval_every} steps (the weights after that many)",
        )  # fmt: skip
    return run.finish(done=result.stopped_by == "steps")


def held_out_panel(report: dict) -> CurvePanel:
    """held_out_curve.png's panel: the held-out loss against steps, beside the loss of a uniform
    prediction and that of the random start (the curve's step 0)."""
    h = report["held_out"]
    curve = h["loss_curve"]
    return CurvePanel(
        f"{report['objective']} stand-in ({h['frames']} held-out frames, fixed views)",
        f"held-out {report['objective']} loss",
        {"teacher / student at that step": ([p[0] for p in curve], [p[1] for p in curve])},
        {
            "uniform prediction (log K)": h["uniform_prediction_loss"],
            "random start (step 0)": h["loss_start"],
        },
    )


def format_encoder_report(report: dict) -> str:
    """A readable summary of pretrain_report.json."""
    tr, h = report["train"], report["held_out"]
    knn = h["knn_caption_accuracy"]
    lines = [
        f"stand-in encoder ({report['objective']}) -> {report['out_dir']}  [{report['note']}]",
        f"data: {report['data']['train_frames']} training + {report['data']['held_out_frames']} held-out frames at "
        f"{report['data']['image_size']} px; ViT {report['encoder']['params'] / 1e3:.0f}k params",
        f"train: {tr['steps']}/{tr['horizon_steps']} steps ({tr['stopped_by']}), {tr['steps_per_s'] or float('nan'):.3f} "
        f"steps/s, loss {tr['first_10pct']['loss']:.4f} -> {tr['last_10pct']['loss']:.4f}"
        if tr["first_10pct"]
        else f"train: {tr['steps']} steps",
        f"held-out loss {h['loss_start']:.4f} -> {h['loss_end']:.4f} (uniform prediction {h['uniform_prediction_loss']:.4f}); "
        "curve " + ", ".join(f"{s}:{v:.3f}" for s, v in h["loss_curve"]),
    ]
    if tr["last_10pct"]:
        lines.append(
            f"teacher entropy H(P_t) {tr['last_10pct']['teacher_entropy']:.3f}, of the batch mean "
            f"{tr['last_10pct']['teacher_mean_entropy']:.3f} nats (collapse: both ~0, or H(P_t) ~ log K)"
        )
    for name, c in h["collapse"].items():
        lines.append(f"  {name:<12} normalised-feature std x sqrt(d) {c['normalized_std_x_sqrt_dim']:.3f}, "
                     f"effective rank {c['effective_rank']:.1f} of {c['dim']}")  # fmt: skip
    lines.append(
        f"k-NN (k={knn['k']}) caption accuracy on held-out frames: trained {knn['trained']:.3f}, random init "
        f"{knn['random_init']:.3f}, pixels {knn['pixels_16x16']:.3f} (chance {knn['chance']:.3f}, {knn['classes']} captions)"
    )
    lines.append("wall time (s): " + ", ".join(f"{k} {x:.1f}" for k, x in report["wall_time_s"].items()))
    return "\n".join(lines)
