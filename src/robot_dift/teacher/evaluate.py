"""The tiny teacher on held-out frames: reconstruction MSE, denoising loss against the random-weight
start it was trained from, which U-Net weights ship, and DDIM samples from held-out captions; and
the same two losses as `HeldOut` measures for the curves over training steps (`held_out_every`).

Every held-out number is measured on the same `eval_frames` frames (`held_out_subset`), the
denoising loss with the same seeded noise at every call, so points of a curve are comparable and
its last point is the final check's number.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F

from robot_dift.backbone.latents import to_signed_unit
from robot_dift.precision import ResolvedPrecision
from robot_dift.teacher.diffusion import TeacherConfig, autocast, denoising_loss, vae_precision
from robot_dift.teacher.phase import HeldOut

EVAL_SEED_OFFSET, SAMPLE_SEED_OFFSET = 2, 3


def held_out_subset(config: TeacherConfig, n_val: int) -> tuple[torch.Tensor, torch.Generator]:
    """The indices of the `eval_frames` held-out frames (of `n_val`, a seeded draw) that every held-out
    number is measured on, and the generator, which `evaluate_teacher` goes on drawing from."""
    gen = torch.Generator().manual_seed(config.seed + EVAL_SEED_OFFSET)
    return torch.randperm(n_val, generator=gen)[: config.eval_frames], gen


@torch.no_grad()
def held_out_recon_mse(
    vae, frames: torch.Tensor, precision: ResolvedPrecision, batch_size: int = 128
) -> float:
    """Reconstruction MSE on [-1, 1] of uint8 frames (N, 3, S, S) through the posterior mode,
    decode(mode(q(z|x))) clamped to [-1, 1]: encoded at `precision`, decoded in fp32, as
    `evaluate_teacher` measures it from the cached latents."""
    device = next(vae.parameters()).device
    x = to_signed_unit(frames, "uint8")  # (N, 3, S, S)
    total = 0.0
    for i in range(0, len(x), batch_size):
        xb = x[i : i + batch_size].to(device)
        with autocast(precision, device.type):
            z = vae.encode(xb).latent_dist.mode()  # (b, 4, S/4, S/4), unscaled
        recon = vae.decode(z.float()).sample.clamp(-1, 1)  # (b, 3, S, S)
        total += float(F.mse_loss(recon.float(), xb, reduction="sum"))
    return total / x.numel()


def denoise_columns(timesteps: Sequence[int]) -> list[str]:
    """The held-out denoising curve's value columns: the loss at each timestep, then their mean."""
    return [f"t{int(t)}" for t in timesteps] + ["mean"]


def vae_held_out(config: TeacherConfig, vae, val_frames: torch.Tensor) -> HeldOut | None:
    """The VAE phase's `HeldOut` (None without `held_out_every`): `held_out_recon_mse` of the
    `held_out_subset` of the held-out frames (N, 3, S, S) uint8, at the VAE's precision."""
    if config.held_out_every is None:
        return None
    frames = val_frames[held_out_subset(config, len(val_frames))[0]]

    def measure() -> dict[str, float]:
        precision = vae_precision(config, next(vae.parameters()).device)
        return {"recon_mse": held_out_recon_mse(vae, frames, precision)}

    return HeldOut(measure, config.held_out_every)


def unet_held_out(
    config: TeacherConfig, unet, ema_unet, ema, scheduler, val_latents: torch.Tensor,
    val_caps: torch.Tensor, text_emb: torch.Tensor,
) -> HeldOut | None:  # fmt: skip
    """The U-Net phase's `HeldOut` (None without `held_out_every`): `held_out_denoising_loss` at
    `eval_timesteps` (and their mean) of the raw weights as they are (`raw_t20`, ..., `raw_mean`) and
    of their EMA, copied into `ema_unet` (`ema_*`), on the `held_out_subset` of the held-out
    latents z0 (N, c, s, s) (scaled) with their captions' embeddings text_emb[val_caps] (n, L, D)."""
    if config.held_out_every is None:
        return None
    idx, _ = held_out_subset(config, len(val_latents))
    z0, cond = val_latents[idx], text_emb[val_caps[idx]]  # (n, c, s, s), (n, L, D)
    ts, names = config.eval_timesteps, denoise_columns(config.eval_timesteps)

    def measure() -> dict[str, float]:
        ema.copy_to(ema_unet.parameters())
        out = {}
        for prefix, model in (("raw", unet), ("ema", ema_unet)):
            losses = held_out_denoising_loss(model, scheduler, z0, cond, ts, config.seed)
            out.update(zip([f"{prefix}_{n}" for n in names], [*losses, float(np.mean(losses))], strict=True))
        return out

    return HeldOut(measure, config.held_out_every)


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
    val_idx, gen = held_out_subset(config, len(val_frames))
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
