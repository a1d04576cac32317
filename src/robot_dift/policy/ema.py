"""EMA of the policy weights with Diffusion Policy's warm-up schedule (diffusers' EMAModel)."""

from __future__ import annotations

from collections.abc import Iterable

import torch
from diffusers.training_utils import EMAModel


def ema_decay(
    step: int, inv_gamma: float = 1.0, power: float = 0.75, max_decay: float = 0.9999, min_decay: float = 0.0
) -> float:
    """decay = clamp(1 - (1 + s / inv_gamma)^-power, min, max), s = step - 1, and 0 for s <= 0.

    The Diffusion Policy / diffusers EMAModel convention (power 0.75, paper Table S1).
    """
    s = max(0, step - 1)
    if s <= 0:
        return 0.0
    return max(min_decay, min(max_decay, 1.0 - (1.0 + s / inv_gamma) ** -power))


def make_ema(
    parameters: Iterable[torch.nn.Parameter],
    power: float = 0.75,
    inv_gamma: float = 1.0,
    max_decay: float = 0.9999,
) -> EMAModel:
    """EMAModel whose frozen parameters are copied, not averaged (EMAModel does so for requires_grad=False)."""
    return EMAModel(
        parameters,
        decay=max_decay,
        min_decay=0.0,
        use_ema_warmup=True,
        inv_gamma=inv_gamma,
        power=power,
        update_after_step=0,
    )
