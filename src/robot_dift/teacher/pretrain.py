"""`pretrain_teacher`: frames -> VAE -> latents -> U-Net -> evaluation -> a diffusers folder.

    0. frames     `teacher.frames` (datasets + random layouts), cached in `<out>.partial/frames.npz`
    1. VAE        `teacher.diffusion.train_vae` (step runner in `<out>.partial/vae/`)
    2. latents    posterior modes of every frame; scaling factor = 1 / std of the training ones
    3. U-Net      `teacher.diffusion.train_unet` (step runner in `<out>.partial/unet/`, with the EMA)
    4. evaluate   `teacher.evaluate` on held-out frames; `ship` picks the EMA or the raw U-Net
    5. export     `<out>/`: unet/ vae/ text_encoder/ tokenizer/ scheduler/ clip_text/ +
                  robot_dift_source.json + teacher_report.json + samples.png, written atomically
                  (+ held_out_curve.png with `held_out_every`)

`held_out_every=N`: both phases also measure their held-out loss (the VAE's reconstruction MSE, the
raw and EMA U-Net's denoising loss at `eval_timesteps`) on the final check's frames every N steps
and after their last, into the report's `held_out_curve`s beside the trivial baselines: where the
curve flattens is where more steps stop paying.

Time budget: after the frames, the VAE gets `vae_time_fraction` of what is left before a final
reserve (max(5 s, 2 %) for the export); the U-Net runs to that reserve, keeping time for the
evaluation (`reserve_steps`: its forwards counted in training steps). A phase that reached its
steps is not retrained by a resume; asking for more steps than a kept checkpoint holds
(`keep_checkpoints=True`) trains on from it. A VAE trained further since the U-Net's checkpoint
restarts the U-Net.
"""

from __future__ import annotations

import copy
import json
import os
import shutil
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from robot_dift.backbone.text import CachedTextEncoder
from robot_dift.io_utils import save_torch_atomic, write_json_atomic
from robot_dift.teacher.diffusion import (
    CONTENT_FIELDS,
    TeacherConfig,
    encode_latents,
    latent_scaling_factor,
    train_unet,
    train_vae,
    unet_precision,
    vae_precision,
)
from robot_dift.teacher.evaluate import denoise_columns, evaluate_teacher, unet_held_out, vae_held_out
from robot_dift.teacher.phase import PhaseResult, checkpoint_extra
from robot_dift.teacher.report import (
    HELD_OUT_PNG,
    CurvePanel,
    save_curves_png,
    save_samples_png,
    to_uint8_hwc,
)
from robot_dift.teacher.standin import StandInRun, standin_config
from robot_dift.teacher.workdir import (
    TimeBudget,
    dataset_fingerprint,
)

SOURCE_FILE = "robot_dift_source.json"
REPORT_FILE = "teacher_report.json"
SAMPLES_FILE = "samples.png"
SOURCE_KIND = "tiny-teacher"


def is_teacher_folder(path: Path) -> bool:
    try:
        return json.loads((path / SOURCE_FILE).read_text()).get("kind") == SOURCE_KIND
    except (OSError, ValueError):
        return False


def teacher_manifest(config: TeacherConfig, datasets: Sequence[str | os.PathLike]) -> dict:
    """What a resume must match: content fields, dataset fingerprints, architectures."""
    content = {k: getattr(config, k) for k in CONTENT_FIELDS}
    if not config.random_layout_frames:  # the task and camera lists matter only with random frames
        content["random_layout_tasks"] = content["random_layout_cameras"] = None
    return {
        "content": content,
        "datasets": [dataset_fingerprint(p) for p in datasets],
        "vae": config.vae_config(),
        "unet": config.unet_config(),
    }


def _raw_latents(path: Path, vae, frames, vae_steps: int, config: TeacherConfig, progress: bool):
    """The frames' unscaled VAE latents, cached beside the run for the VAE step that made them."""
    cached = torch.load(path, weights_only=True) if path.is_file() else None
    if cached is not None and int(cached["vae_step"]) == vae_steps:
        return cached["latents"]
    precision = vae_precision(config, next(vae.parameters()).device)
    raw_latents = encode_latents(vae, frames, precision, progress=progress)  # unscaled
    save_torch_atomic({"latents": raw_latents, "vae_step": torch.tensor(vae_steps)}, path)
    return raw_latents


def _held_out_curves(
    config: TeacherConfig, vae_result: PhaseResult, unet_result: PhaseResult, ev
) -> tuple[dict, dict]:
    """The VAE's and the U-Net's held-out curves with their trivial baselines (the mean training frame;
    the random-weight start and predicting eps = 0), for their report blocks ({} without
    `held_out_every`)."""
    if config.held_out_every is None:
        return {}, {}
    columns = denoise_columns(config.eval_timesteps)
    random_unet = ev.denoise["random_unet"]
    vae = {
        "held_out_every": config.held_out_every,
        "held_out_curve_columns": ["step", "recon_mse"],
        "held_out_curve": vae_result.held_out_curve(["recon_mse"]),
        "held_out_baselines": {"mean_frame_mse": ev.mean_frame_mse},
    }
    unet = {
        "held_out_every": config.held_out_every,
        "held_out_curve_columns": ["step", *columns],
        "held_out_curve": unet_result.held_out_curve([f"raw_{c}" for c in columns]),
        "held_out_curve_ema": unet_result.held_out_curve([f"ema_{c}" for c in columns]),
        "held_out_baselines": {
            "random_unet": [*random_unet, float(np.mean(random_unet))],
            "zero_prediction": 1.0,
        },
    }
    return vae, unet


def _save_held_out_png(path: Path, config: TeacherConfig, report: dict) -> None:
    """held_out_curve.png (with `held_out_every`): the report's curves of both phases and their baselines."""
    if config.held_out_every is None:
        return
    v, u = report["vae"], report["unet"]
    steps = lambda curve: [p[0] for p in curve]  # noqa: E731
    mean = lambda curve: [p[-1] for p in curve]  # noqa: E731
    ts = ", ".join(c[1:] for c in u["held_out_curve_columns"][1:-1])
    panels = [
        CurvePanel(
            "VAE", "held-out reconstruction MSE on [-1, 1]",
            {"VAE": (steps(v["held_out_curve"]), [p[1] for p in v["held_out_curve"]])},
            {"mean training frame": v["held_out_baselines"]["mean_frame_mse"]},
        ),
        CurvePanel(
            "U-Net", f"held-out eps MSE, mean over t = {ts}",
            {"raw weights": (steps(u["held_out_curve"]), mean(u["held_out_curve"])),
             "EMA": (steps(u["held_out_curve_ema"]), mean(u["held_out_curve_ema"]))},
            {"random U-Net (its start)": u["held_out_baselines"]["random_unet"][-1],
             "predicting eps = 0": u["held_out_baselines"]["zero_prediction"]},
        ),
    ]  # fmt: skip
    title = f"tiny teacher: held-out loss every {config.held_out_every} steps (the weights after that many)"
    save_curves_png(path, panels, title)


def _source_and_report(
    config: TeacherConfig, out_dir: Path, frame_set, train_mask, latents, raw_latents, scaling_factor: float,
    vae, unet, vae_result, unet_result, ev,
) -> tuple[dict, dict]:  # fmt: skip
    """The folder's `robot_dift_source.json` (what loading needs) and its report (what the run did)."""
    n_params = lambda m: int(sum(p.numel() for p in m.parameters()))  # noqa: E731
    vae_curve, unet_curve = _held_out_curves(config, vae_result, unet_result, ev)
    latent_shape = list(latents.shape[1:])
    sample_captions = [frame_set.captions[c] for c in ev.sample_captions]
    source = {
        "kind": SOURCE_KIND,
        "seed": config.seed,
        "image_size": config.image_size,
        "latent_shape": latent_shape,
        "scaling_factor": scaling_factor,
        "steps": {"vae": vae_result.steps, "unet": unet_result.steps},
        "unet_weights": ev.shipped,
        "data": frame_set.sources,
        "captions": frame_set.captions,
        "config": config.to_dict(),
    }
    report = {
        "kind": SOURCE_KIND,
        "out_dir": str(out_dir.resolve()),
        "data": {
            "train_frames": int(train_mask.sum()),
            "held_out_frames": int(frame_set.is_val.sum()),
            "image_size": config.image_size,
            "latent_shape": latent_shape,
            "captions": len(frame_set.captions),
            "sources": frame_set.sources,
        },
        "vae": {
            **vae_result.summary({"mse": "mse", "kl": "kl"}),
            "params": n_params(vae),
            "batch_size": config.vae_batch_size,
            "precision": vae_precision(config, next(vae.parameters()).device).as_dict(),
            **vae_curve,
        },
        "latents": {
            "scaling_factor": scaling_factor,
            "unscaled_std": 1.0 / scaling_factor,
            "unscaled_mean": float(raw_latents[train_mask].mean()),
        },
        "unet": {
            **unet_result.summary({"loss": "loss/total"}),
            "params": n_params(unet),
            "batch_size": config.unet_batch_size,
            "precision": unet_precision(config, next(unet.parameters()).device).as_dict(),
            "shipped_weights": ev.shipped,
            **unet_curve,
        },
        "held_out": {
            "frames": ev.frames,
            "recon_mse": ev.recon_mse,
            "mean_frame_mse": ev.mean_frame_mse,
            "denoise_loss": ev.denoise,
        },
        "samples": {
            "file": SAMPLES_FILE,
            "captions": sample_captions,
            "ddim_steps": config.sample_steps,
            "guidance_scale": config.guidance_scale,
        },
        "torch_threads": torch.get_num_threads(),
        "wall_time_s": {},
    }
    return source, report


def _unet_run_dir(work: Path, vae_steps: int) -> tuple[Path, dict]:
    """The U-Net's step-runner folder and its checkpoint's extra; a VAE trained further since that
    checkpoint restarts the U-Net."""
    unet_dir, extra = work / "unet", {"vae_step": vae_steps}
    if checkpoint_extra(unet_dir) not in (None, extra):
        print(
            "pretrain-teacher: the VAE was trained further since the U-Net checkpoint; the U-Net restarts",
            file=sys.stderr,
        )
        shutil.rmtree(unet_dir)
    return unet_dir, extra


def _tiny_components(config: TeacherConfig):
    """SD2.1 block types at CPU widths, every weight seeded by `config.seed` (a second call gives the
    same random start)."""
    # lazy: keeps 'pretrain-*/distill-* --help' free of the diffusers model stack
    from robot_dift.backbone.sd import build_tiny_components

    return build_tiny_components(
        config.seed,
        unet_config={"sample_size": config.latent_size},
        vae_config={"sample_size": config.image_size},
    )


def _eval_reserve_steps(config: TeacherConfig) -> float:
    """The evaluation's U-Net forwards (4 models x timesteps x frames, CFG sampling, and the held-out
    curve's last point: 2 models) in training steps (a forward costs ~1/3 of a training step; 1/2
    leaves a margin), kept at the end of the budget."""
    models = 4 + (2 if config.held_out_every else 0)
    forwards = (
        models * len(config.eval_timesteps) * config.eval_frames
        + 2 * config.num_samples * config.sample_steps
    )
    return forwards / (2 * config.unet_batch_size)


def pretrain_teacher(
    datasets: Sequence[str | os.PathLike],
    out_dir: str | os.PathLike,
    config: TeacherConfig | None = None,
    *,
    progress: bool = True,
    resume: bool = True,
    overwrite: bool = False,
    **overrides,
) -> Path:
    """Train the tiny latent diffusion teacher on the datasets' frames; returns `out_dir`.

    `overrides` are TeacherConfig fields (image_size=64, vae_steps=..., unet_steps=...,
    random_layout_frames=..., seed=..., time_budget_s=...). An existing `out_dir` is only replaced
    with `overwrite=True`, or when `<out_dir>.partial/` holds a run being resumed.
    """
    config = standin_config(TeacherConfig, config, overrides, "pretrain_teacher")
    run = StandInRun.start(
        config, datasets, out_dir, teacher_manifest, what="tiny teacher", is_done=is_teacher_folder,
        resume=resume, overwrite=overwrite, progress=progress,
    )  # fmt: skip
    work, out_dir = run.work, run.out_dir

    # lazy: keeps 'pretrain-*/distill-* --help' free of the diffusers model stack
    from robot_dift.backbone.sd import SDComponents, build_tiny_clip_text
    from robot_dift.policy.ema import make_ema

    # 0. frames --------------------------------------------------------------------------------
    frame_set = run.frames()
    train_frames, train_caps = frame_set.split(val=False)
    val_frames, val_caps = frame_set.split(val=True)
    train_mask = ~frame_set.is_val

    # the VAE gets vae_time_fraction of what is left after the data and before a final reserve
    end = run.deadline()
    vae_deadline = None if end is None else time.monotonic() + config.vae_time_fraction * TimeBudget.left(end)

    components = _tiny_components(config)  # the text encoder and tokenizer ship as built
    vae, unet, scheduler = components.vae, components.unet, components.scheduler
    if progress:
        device = next(vae.parameters()).device
        for p in (vae_precision(config, device), unet_precision(config, device)):
            print(f"pretrain-teacher: {p.what}: {p.requested} -> {p.resolved} ({p.reason})", file=sys.stderr)
    text = CachedTextEncoder(components.tokenizer, components.text_encoder)  # frozen, as SD's is

    # 1. VAE -----------------------------------------------------------------------------------
    with run.phase("vae"):
        vae_result = train_vae(
            vae, train_frames, config, work / "vae", TimeBudget.left(vae_deadline), progress,
            vae_held_out(config, vae, val_frames),
        )  # fmt: skip
        vae.requires_grad_(False).eval()

    # 2. latents -------------------------------------------------------------------------------
    with run.phase("latents"):
        raw_latents = _raw_latents(
            work / "latents.pt", vae, frame_set.frames, vae_result.steps, config, progress
        )
        scaling_factor = latent_scaling_factor(raw_latents[train_mask])
        vae.register_to_config(scaling_factor=scaling_factor)
        latents = raw_latents * scaling_factor  # z0 = mode(q(z|x)) * scaling_factor, (N, 4, s, s)

    # 3. U-Net ---------------------------------------------------------------------------------
    t = time.monotonic()
    text_emb = text(frame_set.captions).float()  # (n_captions, 77, D)
    empty_emb = text([""]).float()  # (1, 77, D)
    unet_dir, unet_extra = _unet_run_dir(work, vae_result.steps)
    ema = make_ema(unet.parameters(), power=config.ema_power, max_decay=config.ema_max_decay)
    ema_unet = copy.deepcopy(unet).requires_grad_(False).eval()  # the EMA's weights go here to be evaluated
    held_out = unet_held_out(
        config, unet, ema_unet, ema, scheduler, latents[frame_set.is_val], val_caps, text_emb
    )
    unet_result = train_unet(
        unet, scheduler, latents[train_mask], train_caps, text_emb, empty_emb, config, unet_dir,
        TimeBudget.left(end), progress, ema, unet_extra, reserve_steps=_eval_reserve_steps(config),
        held_out=held_out,
    )  # fmt: skip
    unet.requires_grad_(False).eval()
    ema_unet.load_state_dict(unet.state_dict())
    ema.copy_to(ema_unet.parameters())
    run.wall["unet"] = time.monotonic() - t

    # 4. evaluation on held-out frames ---------------------------------------------------------
    t = time.monotonic()
    random_unet = _tiny_components(config).unet.eval()  # the random weights the teacher started from
    ev = evaluate_teacher(
        config, vae, unet, ema_unet, random_unet, scheduler, val_frames, val_caps,
        latents[frame_set.is_val], train_frames, text_emb, empty_emb,
    )  # fmt: skip
    del random_unet
    shipped_unet = ema_unet if ev.shipped == "ema" else unet
    run.wall["eval"] = time.monotonic() - t

    # 5. the folder ----------------------------------------------------------------------------
    source, report = _source_and_report(
        config, out_dir, frame_set, train_mask, latents, raw_latents, scaling_factor,
        vae, unet, vae_result, unet_result, ev,
    )  # fmt: skip
    sample_captions = report["samples"]["captions"]
    with run.export(report, REPORT_FILE) as tmp:
        SDComponents(
            shipped_unet, vae, components.text_encoder, components.tokenizer, scheduler
        ).save_pretrained(tmp)
        clip_tokenizer, clip_text = build_tiny_clip_text(config.seed + 1)  # as write_tiny_folder does
        clip_text.save_pretrained(tmp / "clip_text" / "text_encoder")
        clip_tokenizer.save_pretrained(tmp / "clip_text" / "tokenizer")
        write_json_atomic(tmp / SOURCE_FILE, source)
        images = {k: to_uint8_hwc(v) for k, v in ev.images.items()}
        save_samples_png(
            tmp / SAMPLES_FILE, images["frames"], images["recons"], images["samples"], sample_captions,
            f"tiny teacher: VAE {vae_result.steps} steps, U-Net {unet_result.steps} steps; "
            f"held-out recon MSE {ev.recon_mse:.4f}",
        )  # fmt: skip
        _save_held_out_png(tmp / HELD_OUT_PNG, config, report)
    return run.finish(done=vae_result.stopped_by == "steps" and unet_result.stopped_by == "steps")
