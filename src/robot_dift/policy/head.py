"""Diffusion-policy action head: DDPM training loss and DDIM sampling (diffusers schedulers).

Conventions of Diffusion Policy (docs/facts.md section 3): 100 training steps, squaredcos_cap_v2
betas, clip_sample, epsilon prediction; MSE on all H steps (optionally masked at padded steps);
DDIM at inference with `num_inference_steps` (8-16). Actions are normalised to [-1, 1] by the
policy before they reach this head.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from diffusers import DDIMScheduler
from diffusers.utils.torch_utils import randn_tensor
from torch import nn

from robot_dift.config import Config, set_frozen
from robot_dift.policy.unet1d import ConditionalUnet1D


@dataclass(frozen=True)
class HeadConfig(Config):
    down_dims: tuple[int, ...] = (256, 512, 1024)
    kernel_size: int = 5
    n_groups: int = 8
    step_embed_dim: int = 128
    cond_predict_scale: bool = True
    num_train_timesteps: int = 100
    num_inference_steps: int = 10
    beta_schedule: str = "squaredcos_cap_v2"
    clip_sample: bool = True
    mask_padding_loss: bool = False  # Diffusion Policy trains on padded steps too
    noise_samples_per_obs: int = 1  # reuse one observation encoding for several noise draws

    def __post_init__(self):
        set_frozen(self, "down_dims", tuple(self.down_dims))
        if not 1 <= self.num_inference_steps <= self.num_train_timesteps:
            raise ValueError(f"need 1 <= {self.num_inference_steps=} <= {self.num_train_timesteps=}")
        if self.noise_samples_per_obs < 1:
            raise ValueError(f"{self.noise_samples_per_obs=} must be >= 1")
        if any(d % self.n_groups for d in self.down_dims):
            raise ValueError(f"every down dim {self.down_dims} must be divisible by {self.n_groups=}")


class DiffusionActionHead(nn.Module):
    def __init__(self, config: HeadConfig, action_dim: int, horizon: int, global_cond_dim: int):
        super().__init__()
        levels = len(config.down_dims) - 1
        if horizon % (2**levels):
            raise ValueError(
                f"horizon={horizon} must be divisible by 2**{levels} for down_dims {config.down_dims}"
            )
        self.config, self.action_dim, self.horizon = config, action_dim, horizon
        self.unet = ConditionalUnet1D(
            action_dim,
            global_cond_dim,
            config.step_embed_dim,
            config.down_dims,
            config.kernel_size,
            config.n_groups,
            config.cond_predict_scale,
        )
        self.scheduler = DDIMScheduler(
            num_train_timesteps=config.num_train_timesteps,
            beta_schedule=config.beta_schedule,
            clip_sample=config.clip_sample,
            prediction_type="epsilon",
            set_alpha_to_one=True,
            steps_offset=0,
        )

    def loss(
        self,
        global_cond: torch.Tensor,
        actions: torch.Tensor,
        action_is_pad: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
        noise: torch.Tensor | None = None,
        timesteps: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """global_cond (B, G), normalised actions (B, H, Da) -> scalar epsilon-MSE.

        With `noise_samples_per_obs` = k each observation encoding serves k noise draws. `noise`
        (B k, H, Da) and `timesteps` (B k,) may be given (e.g. keyed per sample so that the loss does
        not depend on how a global batch is split over processes); else they are drawn here.
        """
        k = self.config.noise_samples_per_obs
        if k > 1:
            global_cond = global_cond.repeat_interleave(k, 0)  # (B k, G): one encoding, k noise draws
            actions = actions.repeat_interleave(k, 0)
            action_is_pad = action_is_pad.repeat_interleave(k, 0) if action_is_pad is not None else None
        if noise is None:
            noise = torch.randn(
                actions.shape, device=actions.device, dtype=actions.dtype, generator=generator
            )
        if timesteps is None:
            timesteps = torch.randint(
                0,
                self.config.num_train_timesteps,
                (actions.shape[0],),
                device=actions.device,
                generator=generator,
            )
        if noise.shape != actions.shape or timesteps.shape != actions.shape[:1]:
            raise ValueError(
                f"noise {tuple(noise.shape)} / timesteps {tuple(timesteps.shape)} must match actions "
                f"{tuple(actions.shape)} (noise_samples_per_obs={k})"
            )
        noise = noise.to(dtype=actions.dtype)  # on the actions' device already (drawn there: robot_dift.rng)
        noisy = self.scheduler.add_noise(actions, noise, timesteps)  # (B k, H, Da)
        pred = self.unet(noisy, timesteps, global_cond)
        err = F.mse_loss(pred.float(), noise.float(), reduction="none")  # (B k, H, Da)
        if self.config.mask_padding_loss and action_is_pad is not None:
            keep = (~action_is_pad)[..., None].float()
            return (err * keep).sum() / (keep.sum() * self.action_dim).clamp_min(1.0)
        return err.mean()

    @torch.no_grad()
    def sample(
        self,
        global_cond: torch.Tensor,
        generator: torch.Generator | Sequence[torch.Generator] | None = None,
        num_inference_steps: int | None = None,
    ) -> torch.Tensor:
        """DDIM sampling: global_cond (B, G) -> normalised actions (B, H, Da).

        `generator` may be one generator for the batch or B generators, one per row: row b's initial
        noise x_T is then drawn from generator b alone, exactly as a batch of one would draw it, so a
        row's actions do not depend on which other rows share its batch (batched evaluation and
        serving). DDIM with eta = 0 draws nothing after x_T.
        """
        b = global_cond.shape[0]
        if isinstance(generator, Sequence):
            generator = list(generator)
            if len(generator) != b:
                raise ValueError(f"got {len(generator)} generators for a batch of {b}; give one per row")
        scheduler = DDIMScheduler.from_config(self.scheduler.config)  # own timestep state, thread-safe
        scheduler.set_timesteps(num_inference_steps or self.config.num_inference_steps)
        x = randn_tensor(
            (b, self.horizon, self.action_dim),
            generator=generator,
            device=global_cond.device,
            dtype=global_cond.dtype,
        )
        for t in scheduler.timesteps.tolist():  # python ints: the U-Net builds its step tensor on x's device
            eps = self.unet(x, t, global_cond)
            x = scheduler.step(eps, t, x, generator=generator).prev_sample
        return x
