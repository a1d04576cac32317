"""Trivial baselines a trained stand-in teacher must beat, and the check built on them.

A tiny teacher trained for too few steps can come out worse than doing nothing: its VAE
reconstructs held-out frames worse than predicting the training set's mean frame, or its U-Net
predicts the noise worse than predicting zero (whose epsilon-MSE is E[eps^2] = 1 per element).
Such a teacher gives Stage I nothing to align to, and nothing downstream says so. These pure
functions compute the baselines and compare a teacher's held-out figures
(`teacher_report.json`'s `held_out` block, written by `pretrain_teacher`) against them, so the
quickstart and the grid can refuse such a teacher with one line.

    mean_frame_mse(train_frames, held_out)    # MSE on [-1, 1] of predicting the mean training frame
    zero_prediction_loss(noise)               # epsilon-MSE of predicting eps = 0: mean(noise^2)
    check = check_teacher_report(report)      # TeacherCheck: passed, message (one line)
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch

__all__ = [
    "TeacherCheck",
    "check_teacher",
    "check_teacher_report",
    "mean_frame_mse",
    "zero_prediction_loss",
]


def _signed_unit(frames: torch.Tensor) -> torch.Tensor:
    """uint8 (N, 3, S, S) in [0, 255] -> float32 in [-1, 1] (floating input is taken as already in [-1, 1])."""
    if frames.dtype == torch.uint8:
        return frames.float() / 127.5 - 1.0
    return frames.float()


def mean_frame_mse(train_frames: torch.Tensor, held_out: torch.Tensor) -> float:
    """MSE (images on [-1, 1]) of predicting every held-out frame by the mean training frame.

    Frames (N, 3, S, S), uint8 in [0, 255] or float in [-1, 1]; the baseline a VAE's held-out
    reconstruction MSE must beat."""
    if train_frames.ndim != 4 or held_out.ndim != 4 or train_frames.shape[1:] != held_out.shape[1:]:
        raise ValueError(
            f"frames must be (N, C, H, W) of one size; got train {tuple(train_frames.shape)} and "
            f"held-out {tuple(held_out.shape)}"
        )
    if len(train_frames) == 0 or len(held_out) == 0:
        raise ValueError(
            f"need frames on both sides, got {len(train_frames)} train and {len(held_out)} held-out"
        )
    mean = _signed_unit(train_frames).mean(0, keepdim=True)
    return float(((_signed_unit(held_out) - mean) ** 2).mean())


def zero_prediction_loss(noise: torch.Tensor | Sequence[torch.Tensor]) -> float:
    """Epsilon-MSE of predicting eps = 0 for these noise draws: mean(noise^2) (1 in expectation).

    The baseline a U-Net's held-out denoising loss must beat (give the same draws it was scored on)."""
    draws = [noise] if isinstance(noise, torch.Tensor) else list(noise)
    if not draws or sum(d.numel() for d in draws) == 0:
        raise ValueError("zero_prediction_loss needs at least one non-empty noise tensor")
    return float(sum(float((d.double() ** 2).sum()) for d in draws) / sum(d.numel() for d in draws))


@dataclass(frozen=True)
class TeacherCheck:
    """A trained teacher's held-out figures against the trivial baselines."""

    recon_mse: float
    mean_frame_mse: float
    denoise_loss: float  # mean over the report's timesteps, the shipped U-Net weights
    zero_prediction_loss: float
    steps: dict[str, int] | None = None  # {"vae": ..., "unet": ...} when known

    @property
    def vae_ok(self) -> bool:
        return self.recon_mse < self.mean_frame_mse

    @property
    def unet_ok(self) -> bool:
        return self.denoise_loss < self.zero_prediction_loss

    @property
    def passed(self) -> bool:
        return self.vae_ok and self.unet_ok

    def failures(self) -> list[str]:
        out = []
        if not self.vae_ok:
            out.append(
                f"held-out reconstruction MSE {self.recon_mse:.3f} is not below the mean frame's "
                f"{self.mean_frame_mse:.3f}"
            )
        if not self.unet_ok:
            out.append(
                f"held-out denoising loss {self.denoise_loss:.3f} is not below predicting zero's "
                f"{self.zero_prediction_loss:.3f}"
            )
        return out

    def message(self, where: str = "the teacher", advice: str = "") -> str:
        """One line: what happened (and, given `advice`, what to do); '' when the check passed."""
        if self.passed:
            return ""
        steps = (
            f" (VAE {self.steps.get('vae')} steps, U-Net {self.steps.get('unet')} steps)"
            if self.steps
            else ""
        )
        line = f"{where} does not beat the trivial baselines{steps}: " + "; ".join(self.failures())
        return f"{line}; {advice}" if advice else line

    def to_dict(self) -> dict[str, Any]:
        return {
            **asdict(self),
            "vae_beats_mean_frame": self.vae_ok,
            "unet_beats_zero_prediction": self.unet_ok,
            "passed": self.passed,
        }


def check_teacher_report(report: Mapping[str, Any], steps: Mapping[str, int] | None = None) -> TeacherCheck:
    """The check from a `teacher_report.json` dict (its `held_out` block; steps from its vae/unet blocks)."""
    try:
        held = report["held_out"]
        denoise = held["denoise_loss"]
        losses = [float(v) for v in denoise["teacher"]]
        values = (float(held["recon_mse"]), float(held["mean_frame_mse"]), float(denoise["zero_prediction"]))
    except (KeyError, TypeError) as err:
        raise ValueError(
            f"not a tiny-teacher report (missing {err}); expected held_out.recon_mse, held_out.mean_frame_mse "
            "and held_out.denoise_loss.{teacher, zero_prediction}, as pretrain_teacher writes them"
        ) from None
    if not losses or not all(map(math.isfinite, [*losses, *values])):
        raise ValueError(f"teacher report has no finite held-out figures: {held!r}")
    if steps is None and isinstance(report.get("vae"), Mapping) and isinstance(report.get("unet"), Mapping):
        steps = {"vae": int(report["vae"]["steps"]), "unet": int(report["unet"]["steps"])}
    return TeacherCheck(
        recon_mse=values[0],
        mean_frame_mse=values[1],
        denoise_loss=sum(losses) / len(losses),
        zero_prediction_loss=values[2],
        steps=dict(steps) if steps is not None else None,
    )


def check_teacher(folder: str | Path) -> TeacherCheck:
    """The check for a finished tiny-teacher folder (reads its teacher_report.json)."""
    from robot_dift.teacher.pretrain import REPORT_FILE  # lazy: pretrain pulls in diffusers

    path = Path(folder) / REPORT_FILE
    if not path.is_file():
        raise FileNotFoundError(f"no {REPORT_FILE} in {folder}: not a finished tiny-teacher folder")
    return check_teacher_report(json.loads(path.read_text()))
