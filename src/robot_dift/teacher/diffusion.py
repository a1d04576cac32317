"""The tiny latent diffusion teacher's recipe: its config, the two losses and the two training phases.

1. VAE: diffusers `AutoencoderKL` (`TINY_VAE_CONFIG`, 64x64x3 -> 16x16x4) trained with
   L = mean (x_hat - x)^2 + kl_weight * KL(q(z|x) || N(0, I)) / (3 H W), x in [-1, 1], z a
   posterior sample (the LDM autoencoder objective of Rombach et al. 2022 with MSE in place of
   L1 + LPIPS; kl_weight 1e-6 as in SD's autoencoder config). Then
   `scaling_factor = 1 / std(mode(q(z|x)))` over the training frames (SD's 0.18215 was fixed the
   same way), registered in the VAE config.
2. U-Net: diffusers `UNet2DConditionModel` (`TINY_UNET_CONFIG`: SD2.1 block types) as a
   text-conditioned latent DDPM, epsilon prediction, SD2.1's schedule (1000 steps, scaled_linear
   betas 0.00085..0.012): L = E_{z0, eps, t} || eps - eps_theta(sqrt(abar_t) z0 + sqrt(1 - abar_t) eps,
   t, c) ||^2 (Ho et al. 2020, Eq. 14), t uniform in [0, 999], c = the caption's token embeddings from
   the tiny CLIP text encoder (frozen, as SD's is), the empty prompt for `caption_dropout` of the
   batch (SD's 10 %, which makes classifier-free guidance possible). An EMA of the U-Net (diffusers
   `EMAModel`, warmup power 0.75) is the runner's EMA.

Both phases run on the step runner (`teacher.phase.run_phase`); batch b of step t is
`global_batch_indices(t, N, B, seed)` (epochs of seeded permutations) and every random draw of it
(posterior sample, eps, t, caption dropout) is keyed by (seed, t, b), so a resumed phase continues
exactly. With `held_out_every`, each phase also measures its held-out loss every that many steps
(`teacher.phase.HeldOut`; what is measured: `teacher.evaluate`), which leaves the weights bitwise
as they would be without it.

Paper symbol -> code: z0 -> `latents` (VAE posterior mode x scaling_factor), eps -> `noise`,
t -> `timesteps`, abar_t -> `scheduler.alphas_cumprod`, c -> `text_emb`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import torch
import torch.nn.functional as F
from tqdm import tqdm

from robot_dift.backbone.latents import LatentEncoder, to_signed_unit
from robot_dift.config import Config, set_frozen
from robot_dift.precision import ResolvedPrecision, resolve_precision
from robot_dift.rng import KeyedRandom
from robot_dift.sim.random_layouts import DEFAULT_RANDOM_LAYOUT_TASKS, check_random_layout_tasks
from robot_dift.teacher.phase import HeldOut, PhaseResult, global_batch_indices, keyed_uniform, run_phase

Precision = Literal["auto", "fp32", "bf16"]
PRECISIONS: tuple[str, ...] = ("auto", "fp32", "bf16")
# what "auto" becomes where the device computes it natively (robot_dift.precision): bf16 autocast was
# faster for the VAE on a CPU with AMX, fp32 faster for the U-Net at this width on every CPU measured
VAE_PREFERS, UNET_PREFERS = "bf16", "fp32"
ShipWeights = Literal["auto", "ema", "raw"]
SHIP_WEIGHTS: tuple[str, ...] = ("auto", "ema", "raw")
# keyed streams of the two phases' random draws (seed offsets keep the phases' batches apart)
VAE_SEED_OFFSET, UNET_SEED_OFFSET = 0, 1
STREAM_POSTERIOR, STREAM_NOISE, STREAM_TIMESTEP, STREAM_CAPTION_DROP = 0, 1, 2, 3


@dataclass(frozen=True)
class TeacherConfig(Config):
    """Everything that decides the trained teacher (written into robot_dift_source.json).

    Content fields (`CONTENT_FIELDS`: data selection, resolution, seed) must match for a resume; the
    training knobs (steps, learning rates, budgets) may change between runs.
    """

    image_size: int = 64  # square frame side; latents are image_size / 4
    vae_steps: int = 240
    unet_steps: int = 800
    vae_batch_size: int = 32
    unet_batch_size: int = 64
    vae_lr: float = 1e-3
    unet_lr: float = 1e-3
    warmup_steps: int = 20  # linear LR warmup of both phases
    weight_decay: float = 0.0
    kl_weight: float = 1e-6
    caption_dropout: float = 0.1  # fraction of U-Net samples conditioned on the empty prompt
    grad_clip: float = 1.0
    ship: ShipWeights = "auto"  # U-Net weights written out: EMA, raw, or the better on held-out frames
    ema_power: float = 0.75
    ema_max_decay: float = 0.9999
    vae_precision: Precision = "auto"  # bf16 autocast only where the device computes bf16 natively
    unet_precision: Precision = "auto"  # fp32 (its preference at this width) unless asked otherwise
    val_fraction: float = 0.1  # held-out episodes (and random layouts)
    frame_stride: int = 1  # take every n-th frame of each episode
    random_layout_frames: int = 0  # extra frames (all cameras counted) from random MetaWorld layouts
    random_layout_tasks: tuple[str, ...] = DEFAULT_RANDOM_LAYOUT_TASKS
    random_layout_cameras: tuple[str, ...] | None = None  # None: the datasets' cameras if MetaWorld ones
    seed: int = 0
    time_budget_s: float | None = None  # whole run; each phase stops gracefully at its share
    vae_time_fraction: float = 0.25  # share of the training time (after data) given to the VAE
    checkpoint_every_s: float = 60.0
    eval_frames: int = 64  # held-out frames used for the report's metrics
    eval_timesteps: tuple[int, ...] = (20, 261, 500, 800)
    held_out_every: int | None = None  # held-out loss of both phases every N steps (None: at the end only)
    num_samples: int = 8  # columns of samples.png
    sample_steps: int = 30  # DDIM steps of the samples
    guidance_scale: float = 2.0  # classifier-free guidance of the samples (1 = conditional only)
    keep_checkpoints: bool = False  # keep <out>.partial/ after success (to train on later)

    def __post_init__(self) -> None:
        set_frozen(self, "random_layout_tasks", tuple(self.random_layout_tasks))
        set_frozen(self, "eval_timesteps", tuple(int(t) for t in self.eval_timesteps))
        if self.random_layout_cameras is not None:
            if isinstance(self.random_layout_cameras, str):
                raise ValueError(
                    f"random_layout_cameras must be a tuple of names, got {self.random_layout_cameras!r}"
                )
            set_frozen(self, "random_layout_cameras", tuple(self.random_layout_cameras))
        if not (
            isinstance(self.image_size, int) and 32 <= self.image_size <= 512 and self.image_size % 32 == 0
        ):
            raise ValueError(
                f"image_size must be a multiple of 32 in [32, 512] (VAE /4, then the U-Net halves the "
                f"latent 3 times), got {self.image_size=}"
            )
        for name in ("vae_steps", "unet_steps"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {name}={getattr(self, name)}")
        for name in ("vae_batch_size", "unet_batch_size", "frame_stride", "num_samples", "sample_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {name}={getattr(self, name)}")
        for name in ("vae_lr", "unet_lr", "checkpoint_every_s", "grad_clip"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {name}={getattr(self, name)}")
        for name in ("warmup_steps", "random_layout_frames", "kl_weight", "weight_decay"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {name}={getattr(self, name)}")
        if not 0.0 <= self.caption_dropout < 1.0:
            raise ValueError(f"caption_dropout must be in [0, 1), got {self.caption_dropout=}")
        if not 0.0 < self.val_fraction < 1.0:
            raise ValueError(
                f"val_fraction must be in (0, 1) (the report needs held-out frames), got {self.val_fraction=}"
            )
        if not 0.0 < self.vae_time_fraction < 1.0:
            raise ValueError(f"vae_time_fraction must be in (0, 1), got {self.vae_time_fraction=}")
        if not 0.0 < self.ema_max_decay < 1.0 or self.ema_power <= 0:
            raise ValueError(
                f"need 0 < ema_max_decay < 1 and ema_power > 0, got {self.ema_max_decay=}, {self.ema_power=}"
            )
        if self.ship not in SHIP_WEIGHTS:
            raise ValueError(f"ship={self.ship!r}; allowed: {SHIP_WEIGHTS}")
        for name in ("vae_precision", "unet_precision"):
            if getattr(self, name) not in PRECISIONS:
                raise ValueError(f"{name}={getattr(self, name)!r}; allowed: {PRECISIONS}")
        if self.time_budget_s is not None and not self.time_budget_s > 0:
            raise ValueError(f"time_budget_s must be > 0 seconds (or None), got {self.time_budget_s=}")
        if self.eval_frames < 1:
            raise ValueError(f"eval_frames must be >= 1, got {self.eval_frames=}")
        if self.held_out_every is not None and not (
            isinstance(self.held_out_every, int) and self.held_out_every >= 1
        ):
            raise ValueError(f"held_out_every must be an integer >= 1 (or None), got {self.held_out_every=}")
        bad = [t for t in self.eval_timesteps if not 0 <= t <= 999]
        if bad or not self.eval_timesteps:
            raise ValueError(
                f"eval_timesteps must be non-empty integers in [0, 999], got {self.eval_timesteps}"
            )
        if self.guidance_scale < 1.0:
            raise ValueError(f"guidance_scale must be >= 1 (1 = no guidance), got {self.guidance_scale=}")
        if self.random_layout_frames:
            if not self.random_layout_tasks:
                raise ValueError("random_layout_frames > 0 needs at least one task in random_layout_tasks")
            check_random_layout_tasks(self.random_layout_tasks)

    @property
    def latent_size(self) -> int:
        return self.image_size // 4

    def vae_config(self) -> dict:
        # lazy: keeps 'distill-latent-encoder --help' free of the diffusers model stack
        from robot_dift.backbone.sd import TINY_VAE_CONFIG

        return dict(TINY_VAE_CONFIG, sample_size=self.image_size)

    def unet_config(self) -> dict:
        # lazy: keeps 'distill-latent-encoder --help' free of the diffusers model stack
        from robot_dift.backbone.sd import TINY_UNET_CONFIG

        return dict(TINY_UNET_CONFIG, sample_size=self.latent_size)


CONTENT_FIELDS = (
    "image_size",
    "val_fraction",
    "frame_stride",
    "random_layout_frames",
    "random_layout_tasks",
    "random_layout_cameras",
    "seed",
)


# -- losses ----------------------------------------------------------------------------------------


def vae_loss(
    recon: torch.Tensor, target: torch.Tensor, kl_per_sample: torch.Tensor, kl_weight: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """LDM autoencoder loss with MSE reconstruction: mean (x_hat - x)^2 + kl_weight * KL / (3 H W).

    recon, target: (B, 3, H, W) in [-1, 1]; kl_per_sample: (B,) KL(q(z|x) || N(0, I)) summed over the
    latent. Dividing the summed KL by the pixel count keeps SD's ratio of KL to a per-sample summed
    reconstruction term. Returns (loss, mse, mean KL per sample).
    """
    mse = F.mse_loss(recon.float(), target.float())
    kl = kl_per_sample.float().mean()
    return mse + kl_weight * kl / target[0].numel(), mse, kl


def denoising_loss(
    unet, scheduler, z0: torch.Tensor, noise: torch.Tensor, timesteps: torch.Tensor, cond: torch.Tensor
) -> torch.Tensor:
    """Ho et al. 2020, Eq. 14: mean || eps - eps_theta(sqrt(abar_t) z0 + sqrt(1 - abar_t) eps, t, c) ||^2.

    z0, noise (B, c, s, s); timesteps (B,) int64; cond (B, L, D). A scalar (mean over elements)."""
    zt = scheduler.add_noise(z0, noise, timesteps)  # z_t = sqrt(abar_t) z0 + sqrt(1 - abar_t) eps
    pred = unet(zt, timesteps, cond).sample  # (B, c, s, s)
    return F.mse_loss(pred.float(), noise.float())


def latent_scaling_factor(latents: torch.Tensor) -> float:
    """1 / std of the (unscaled) training latents, so that scaled latents have unit variance."""
    std = float(latents.float().std())
    if not math.isfinite(std) or std <= 0:
        raise RuntimeError(f"the VAE's training latents have std {std}; cannot set a scaling factor")
    return 1.0 / std


def vae_precision(config: TeacherConfig, device: torch.device | str = "cpu") -> ResolvedPrecision:
    return resolve_precision(config.vae_precision, device, prefer=VAE_PREFERS, what="vae_precision")


def unet_precision(config: TeacherConfig, device: torch.device | str = "cpu") -> ResolvedPrecision:
    return resolve_precision(config.unet_precision, device, prefer=UNET_PREFERS, what="unet_precision")


def autocast(precision: str | ResolvedPrecision, device_type: str = "cpu"):
    """bf16 autocast when `precision` (resolved, or "fp32" / "bf16") is bf16."""
    name = precision.resolved if isinstance(precision, ResolvedPrecision) else precision
    if name not in ("fp32", "bf16"):
        raise ValueError(f"autocast needs a resolved precision (fp32 or bf16), got {name!r}")
    return torch.autocast(device_type, dtype=torch.bfloat16, enabled=name == "bf16")


# -- the two phases ----------------------------------------------------------------------------------


def train_vae(
    vae,
    frames_train: torch.Tensor,
    config: TeacherConfig,
    run_dir: Path,
    budget_s: float | None,
    progress: bool,
    held_out: HeldOut | None = None,
) -> PhaseResult:
    """Phase 1: the AutoencoderKL on training frames (N, 3, S, S) uint8 (`held_out`: measured every
    `held_out.every` steps)."""
    n, batch, seed = len(frames_train), config.vae_batch_size, config.seed + VAE_SEED_OFFSET

    def step_fn(step: int, acc) -> tuple[torch.Tensor, dict[str, Any]]:
        idx = torch.from_numpy(global_batch_indices(step, n, batch, seed))
        x = to_signed_unit(frames_train[idx], "uint8").to(acc.device)  # (B, 3, S, S) in [-1, 1]
        with autocast(vae_precision(config, acc.device), acc.device.type):
            posterior = vae.encode(x).latent_dist
            eps = KeyedRandom(seed, step, range(batch), acc.device).randn(
                posterior.mean.shape[1:], STREAM_POSTERIOR
            )
            z = posterior.mean + posterior.std * eps.to(posterior.mean.dtype)  # z ~ q(z|x), (B, 4, S/4, S/4)
            recon = vae.decode(z).sample  # (B, 3, S, S)
        loss, mse, kl = vae_loss(recon, x, posterior.kl(), config.kl_weight)
        return loss, {"loss/total": loss.detach(), "mse": mse.detach(), "kl": kl.detach()}

    return run_phase(
        "vae", run_dir, vae, step_fn, steps=config.vae_steps, lr=config.vae_lr,
        warmup_steps=config.warmup_steps, seed=seed, weight_decay=config.weight_decay,
        grad_clip=config.grad_clip, budget_s=budget_s, save_every_s=config.checkpoint_every_s,
        config=config, progress=progress, held_out=held_out,
    )  # fmt: skip


@torch.no_grad()
def encode_latents(
    vae,
    frames: torch.Tensor,
    precision: str | ResolvedPrecision = "fp32",
    batch_size: int = 256,
    progress: bool = True,
) -> torch.Tensor:
    """Unscaled posterior modes (N, 4, S/4, S/4) float32 of uint8 frames (N, 3, S, S).

    `precision` (resolved) bf16 autocasts the encoder (2x faster on a CPU with AMX, 37x slower on one
    without native bf16; latents within ~1 % of fp32).
    The VAE's scaling factor is set to 1 here (it is what these latents decide)."""

    vae.register_to_config(scaling_factor=1.0)
    encoder = LatentEncoder(vae)  # frozen: eval, no grad
    device = next(vae.parameters()).device
    out = []
    for i in tqdm(range(0, len(frames), batch_size), desc="latents", disable=not progress, leave=False):
        with autocast(precision, device.type):
            out.append(encoder(frames[i : i + batch_size].to(device), "uint8").float().cpu())  # (b, 4, s, s)
    return torch.cat(out)


def train_unet(
    unet,
    scheduler,
    latents: torch.Tensor,
    caption_ids: torch.Tensor,
    text_emb: torch.Tensor,
    empty_emb: torch.Tensor,
    config: TeacherConfig,
    run_dir: Path,
    budget_s: float | None,
    progress: bool,
    ema,
    extra_state: dict,
    reserve_steps: float = 0.0,
    held_out: HeldOut | None = None,
) -> PhaseResult:
    """Phase 2: epsilon-prediction latent DDPM on scaled latents z0 (N, 4, s, s), text-conditioned
    by text_emb[caption_ids] (n_captions, L, D); empty_emb (1, L, D) for the dropped captions
    (`held_out`: measured every `held_out.every` steps)."""
    n, batch, seed = len(latents), config.unet_batch_size, config.seed + UNET_SEED_OFFSET
    T = scheduler.config.num_train_timesteps

    def step_fn(step: int, acc) -> tuple[torch.Tensor, dict[str, Any]]:
        idx = torch.from_numpy(global_batch_indices(step, n, batch, seed))
        rng = KeyedRandom(seed, step, range(batch), acc.device)
        z0 = latents[idx].to(acc.device)  # (B, 4, s, s)
        noise = rng.randn(z0.shape[1:], STREAM_NOISE)  # eps ~ N(0, I)
        timesteps = rng.randint(0, T, STREAM_TIMESTEP)  # t ~ U{0..T-1}
        drop = (
            keyed_uniform(seed, step, range(batch), (), STREAM_CAPTION_DROP).to(acc.device)
            < config.caption_dropout
        )
        cond = torch.where(drop[:, None, None], empty_emb, text_emb[caption_ids[idx]]).to(
            acc.device
        )  # (B, L, D)
        with autocast(unet_precision(config, acc.device), acc.device.type):
            loss = denoising_loss(unet, scheduler, z0, noise, timesteps, cond)
        return loss, {"loss/total": loss.detach()}

    return run_phase(
        "unet", run_dir, unet, step_fn, steps=config.unet_steps, lr=config.unet_lr,
        warmup_steps=config.warmup_steps, seed=seed, weight_decay=config.weight_decay,
        grad_clip=config.grad_clip, budget_s=budget_s, reserve_steps=reserve_steps, ema=ema,
        extra_state=extra_state, save_every_s=config.checkpoint_every_s, config=config, progress=progress,
        held_out=held_out,
    )  # fmt: skip
