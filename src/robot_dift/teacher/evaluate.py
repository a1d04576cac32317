"""The tiny teacher on held-out frames: reconstruction MSE, denoising loss against the random-weight
start it was trained from, which U-Net weights ship, and DDIM samples from held-out captions."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F

from robot_dift.backbone.latents import to_signed_unit
from robot_dift.teacher.diffusion import TeacherConfig, denoising_loss

EVAL_SEED_OFFSET, SAMPLE_SEED_OFFSET = 2, 3


@torch.no_grad()
def held_out_denoising_loss(
    unet,
    scheduler,
    z0: torch.Tensor,
    cond: torch.Tensor,
    timesteps: Sequence[int],
    seed: int,
    batch_size: int = 128,
) -> list[float]:
    """Held-out epsilon MSE at each fixed timestep, with the same seeded noise for every model.

    z0 (N, c, s, s) scaled latents; cond (N, L, D)."""
    unet.eval()
    out = []
    for t in timesteps:
        noise = torch.randn(z0.shape, generator=torch.Generator().manual_seed(seed + int(t)))  # (N, c, s, s)
        total = 0.0
        for i in range(0, len(z0), batch_size):
            sl = slice(i, i + batch_size)
            tt = torch.full((len(z0[sl]),), int(t), dtype=torch.int64)
            total += (
                float(denoising_loss(unet, scheduler, z0[sl], noise[sl], tt, cond[sl])) * noise[sl].numel()
            )
        out.append(total / noise.numel())
    return out


@torch.no_grad()
def ddim_sample(
    unet,
    scheduler_config: dict,
    cond: torch.Tensor,
    uncond: torch.Tensor,
    latent_shape: tuple[int, int, int],
    steps: int,
    guidance_scale: float,
    seed: int,
) -> torch.Tensor:
    """DDIM (eta = 0) samples z0 (n, c, s, s) with classifier-free guidance:
    eps = eps(z, t, "") + w (eps(z, t, c) - eps(z, t, "")) (Ho & Salimans 2022)."""
    from diffusers import DDIMScheduler  # lazy: heavy dependency (diffusers)

    sched = DDIMScheduler.from_config(scheduler_config, set_alpha_to_one=False)
    sched.set_timesteps(steps)
    n = cond.shape[0]
    z = torch.randn((n, *latent_shape), generator=torch.Generator().manual_seed(seed))  # z_T ~ N(0, I)
    for t in sched.timesteps:
        eps_c, eps_u = unet(torch.cat([z, z]), t, torch.cat([cond, uncond])).sample.chunk(
            2
        )  # (n, c, s, s) x 2
        eps = eps_u + guidance_scale * (eps_c - eps_u)
        z = sched.step(eps, t, z).prev_sample
    return z


def pick_sample_frames(caption_ids: torch.Tensor, k: int) -> torch.Tensor:
    """k indices into `caption_ids`, cycling over its distinct captions (so the samples cover them)."""
    order = sorted(set(caption_ids.tolist()))
    show = []
    for i in range(k):
        candidates = (caption_ids == order[i % len(order)]).nonzero().flatten()
        show.append(int(candidates[(i // len(order)) % len(candidates)]))
    return torch.tensor(show)


@dataclass
class TeacherEvaluation:
    frames: int
    recon_mse: float
    mean_frame_mse: float
    denoise: dict  # per-timestep losses of the EMA, raw, random-start and wrong-caption U-Nets
    shipped: str  # "ema" or "raw"
    images: dict[str, torch.Tensor] = field(
        default_factory=dict
    )  # frames/recons/samples (k, 3, S, S) in [-1, 1]
    sample_captions: list[int] = field(default_factory=list)  # caption ids of the samples


@torch.no_grad()
def evaluate_teacher(
    config: TeacherConfig,
    vae,
    unet,
    ema_unet,
    random_unet,
    scheduler,
    val_frames: torch.Tensor,
    val_caps: torch.Tensor,
    val_latents: torch.Tensor,
    train_frames: torch.Tensor,
    text_emb: torch.Tensor,
    empty_emb: torch.Tensor,
) -> TeacherEvaluation:
    """`eval_frames` seeded held-out frames (N, 3, S, S) uint8 with their scaled latents z0: reconstruction
    MSE on [-1, 1] (vs predicting the training mean frame), denoising loss at `eval_timesteps` for the
    EMA and raw U-Nets and the random-weight U-Net they started from, the shipped weights' loss with
    shuffled captions, and DDIM samples from the captions of `num_samples` frames."""
    gen = torch.Generator().manual_seed(config.seed + EVAL_SEED_OFFSET)
    val_idx = torch.randperm(len(val_frames), generator=gen)[: config.eval_frames]
    ev_frames, ev_caps, ev_latents = val_frames[val_idx], val_caps[val_idx], val_latents[val_idx]
    scaling_factor = float(vae.config.scaling_factor)
    x = to_signed_unit(ev_frames, "uint8")  # (n, 3, S, S)
    recon = torch.cat(
        [vae.decode(ev_latents[i : i + 128] / scaling_factor).sample for i in range(0, len(x), 128)]
    )
    recon_mse = float(F.mse_loss(recon.clamp(-1, 1), x))
    mean_frame = to_signed_unit(train_frames.float().mean(0, keepdim=True) / 255.0, "0_1")  # (1, 3, S, S)
    mean_frame_mse = float(F.mse_loss(mean_frame.expand_as(x), x))
    cond = text_emb[ev_caps]  # (n, L, D)
    shuffled = text_emb[ev_caps[torch.randperm(len(ev_caps), generator=gen)]]
    ts, seed = config.eval_timesteps, config.seed
    denoise = {
        "timesteps": list(ts),
        "teacher_ema": held_out_denoising_loss(ema_unet, scheduler, ev_latents, cond, ts, seed),
        "teacher_raw": held_out_denoising_loss(unet, scheduler, ev_latents, cond, ts, seed),
        "random_unet": held_out_denoising_loss(random_unet, scheduler, ev_latents, cond, ts, seed),
    }
    # which weights ship: as configured, or ("auto") the lower mean held-out denoising loss; the EMA
    # lags far behind the raw weights in runs of a few hundred steps
    shipped = config.ship
    if shipped == "auto":
        shipped = "ema" if np.mean(denoise["teacher_ema"]) <= np.mean(denoise["teacher_raw"]) else "raw"
    best = ema_unet if shipped == "ema" else unet
    denoise["shipped"] = shipped
    denoise["teacher"] = denoise[f"teacher_{shipped}"]
    denoise["teacher_shuffled_captions"] = held_out_denoising_loss(
        best, scheduler, ev_latents, shuffled, ts, seed
    )
    denoise["zero_prediction"] = 1.0  # E||eps||^2 per element: the loss of predicting eps = 0

    show = pick_sample_frames(ev_caps, config.num_samples)
    sample_caps = ev_caps[show]
    k = len(show)
    z = ddim_sample(
        best, dict(scheduler.config), text_emb[sample_caps], empty_emb.expand(k, -1, -1),
        tuple(ev_latents.shape[1:]), config.sample_steps, config.guidance_scale, config.seed + SAMPLE_SEED_OFFSET,
    )  # fmt: skip
    samples = vae.decode(z / scaling_factor).sample  # (k, 3, S, S)
    return TeacherEvaluation(
        frames=len(ev_frames),
        recon_mse=recon_mse,
        mean_frame_mse=mean_frame_mse,
        denoise=denoise,
        shipped=shipped,
        images={"frames": x[show], "recons": recon[show], "samples": samples},
        sample_captions=sample_caps.tolist(),
    )
