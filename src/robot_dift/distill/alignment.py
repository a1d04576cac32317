"""Alignment loss (paper Eqs. 2-3 / S4.2) and the annealed weight lambda(t) (Eq. 4)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Literal

import torch
import torch.nn.functional as F


def cosine_alignment_terms(
    projected: Mapping[str, torch.Tensor], teacher: Mapping[str, torch.Tensor]
) -> dict[str, torch.Tensor]:
    """Per-map term E_tokens[1 - <u^(k), v^(k)>] (Eqs. 2-3).

    u^(k) = g_phi^(k)(s^(k), tau) / ||.||_2 and v^(k) = sg(f^(k)_tau) / ||.||_2 are normalised along
    channels at every spatial position (token); the term is the mean over batch (views included)
    and tokens of one minus their cosine. `projected[k]` and `teacher[k]`: (N, C_k, H_k, W_k).
    """
    terms = {}
    for k, u in projected.items():
        if k not in teacher:
            raise KeyError(f"teacher has no map {k!r}; it has {sorted(teacher)}")
        v = teacher[k].detach()  # sg(.): the Teacher is a fixed anchor
        if u.shape != v.shape:
            raise ValueError(
                f"map {k!r}: student/projected shape {tuple(u.shape)} != teacher {tuple(v.shape)}"
            )
        cos = F.cosine_similarity(u.float(), v.float(), dim=1, eps=1e-8)  # (N, H, W)
        terms[k] = (1.0 - cos).mean()
    return terms


def alignment_loss(
    projected: Mapping[str, torch.Tensor],
    teacher: Mapping[str, torch.Tensor],
    weights: Mapping[str, float] | None = None,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """L_align = sum_k w_k (1 - cos) (Eq. 3); returns (total, {k: unweighted term}) for logging."""
    terms = cosine_alignment_terms(projected, teacher)
    weights = dict(weights or {})
    unknown = set(weights) - set(terms)
    if unknown:
        raise KeyError(
            f"weights given for maps that are not aligned: {sorted(unknown)}; aligned: {sorted(terms)}"
        )
    total = sum(weights.get(k, 1.0) * t for k, t in terms.items())
    return total, terms


LambdaMode = Literal["anneal", "constant", "no-align"]
LAMBDA_MODES: tuple[str, ...] = ("anneal", "constant", "no-align")
# spellings that meant something else once: Stage I without alignment was lambda_mode "none", which
# read like a grid spec's stage1 = "none" (no Stage I at all)
RENAMED_LAMBDA_MODES = {"none": "no-align"}


def check_lambda_mode(mode: str) -> str:
    """`mode` if it is a lambda mode; else one clear error (an old spelling names its new one)."""
    if mode in RENAMED_LAMBDA_MODES:
        raise ValueError(
            f"lambda_mode={mode!r} is now {RENAMED_LAMBDA_MODES[mode]!r} (Stage I without alignment; "
            f'"none" read like no Stage I at all)'
        )
    if mode not in LAMBDA_MODES:
        raise ValueError(f"lambda_mode={mode!r}; allowed: {', '.join(map(repr, LAMBDA_MODES))}")
    return mode


def alignment_weight(
    step: int,
    total_steps: int,
    lambda_0: float = 0.1,
    lambda_min: float = 0.001,
    decay_fraction: float = 0.5,
    mode: LambdaMode = "anneal",
) -> float:
    """lambda(t) = lambda_min + (lambda_0 - lambda_min) * max(0, 1 - t / T_decay) (Eq. 4).

    t is the absolute optimiser step (it continues across resume), T_decay = floor(decay_fraction * T).
    mode="constant" returns lambda_0 at every step (the NoAnneal ablation); "no-align" returns 0 (no
    alignment: the training job then builds no Teacher at all).
    """
    check_lambda_mode(mode)
    if mode == "constant":
        return float(lambda_0)
    if mode == "no-align":
        return 0.0
    if step < 0 or total_steps <= 0:
        raise ValueError(f"need step >= 0 and total_steps > 0; got step={step}, total_steps={total_steps}")
    t_decay = max(1, int(decay_fraction * total_steps))
    return float(lambda_min + (lambda_0 - lambda_min) * max(0.0, 1.0 - step / t_decay))
