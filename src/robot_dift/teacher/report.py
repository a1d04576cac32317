"""What a stand-in run leaves for people: the tiny teacher's samples.png, held_out_curve.png (both
stand-ins: held-out loss against steps, the baselines as horizontal lines) and the summary table of
teacher_report.json."""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from robot_dift.io_utils import atomic_file

HELD_OUT_PNG = "held_out_curve.png"


def to_uint8_hwc(x: torch.Tensor) -> np.ndarray:
    """(n, 3, H, W) in [-1, 1] -> (n, H, W, 3) uint8."""
    return ((x.clamp(-1, 1) + 1) * 127.5).round().to(torch.uint8).permute(0, 2, 3, 1).numpy()


def _wrap(text: str, width: int = 22, max_lines: int = 4) -> str:
    lines, line = [], ""
    for w in text.split():
        if len(line) + len(w) > width:
            lines.append(line)
            line = w
        else:
            line = f"{line} {w}".strip()
    lines.append(line)
    return "\n".join(lines[:max_lines])


def save_samples_png(
    path: str | os.PathLike,
    frames: np.ndarray,
    recons: np.ndarray,
    samples: np.ndarray,
    sample_captions: Sequence[str],
    title: str,
) -> None:
    """A 3-row grid: held-out frames, their reconstructions, DDIM samples (captions underneath);
    images (n, H, W, 3) uint8."""
    import matplotlib  # lazy: heavy dependency (matplotlib), plotting only

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # lazy: heavy dependency (matplotlib), plotting only

    n = len(frames)
    fig, axes = plt.subplots(3, n, figsize=(1.6 * n, 5.6), squeeze=False)
    rows = [("held-out frame", frames), ("reconstruction", recons), ("DDIM sample", samples)]
    for r, (label, images) in enumerate(rows):
        for c in range(n):
            ax = axes[r, c]
            ax.imshow(images[c], interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            if c == 0:
                ax.set_ylabel(label, fontsize=8)
            if r == 2:
                ax.set_xlabel(_wrap(sample_captions[c]), fontsize=5)
    fig.suptitle(title, fontsize=8)
    fig.tight_layout()
    with atomic_file(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)


@dataclass(frozen=True)
class CurvePanel:
    """One panel of held_out_curve.png: curves (label -> (steps, values)) and baselines (label -> a
    value, drawn as a horizontal line)."""

    title: str
    ylabel: str
    curves: Mapping[str, tuple[Sequence[int], Sequence[float]]]
    baselines: Mapping[str, float]


def save_curves_png(path: str | os.PathLike, panels: Sequence[CurvePanel], title: str) -> None:
    """Held-out loss against training steps, one panel per phase, each baseline a dashed line."""
    import matplotlib  # lazy: heavy dependency (matplotlib), plotting only

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # lazy: heavy dependency (matplotlib), plotting only

    fig, axes = plt.subplots(1, len(panels), figsize=(5.0 * len(panels), 3.6), squeeze=False)
    for ax, panel in zip(axes[0], panels, strict=True):
        for label, (steps, values) in panel.curves.items():
            ax.plot(steps, values, marker="o", markersize=3, label=label)
        for i, (label, value) in enumerate(panel.baselines.items()):
            ax.axhline(value, color=f"C{len(panel.curves) + i}", linestyle="--", linewidth=1, label=label)
        ax.set_title(panel.title, fontsize=9)
        ax.set_xlabel("training step", fontsize=8)
        ax.set_ylabel(panel.ylabel, fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    with atomic_file(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)


def format_report(report: dict) -> str:
    """A readable summary table of teacher_report.json."""
    v, u, h = report["vae"], report["unet"], report["held_out"]
    d = h["denoise_loss"]
    data = report["data"]
    lines = [
        f"tiny teacher -> {report['out_dir']}",
        f"data: {data['train_frames']} training + {data['held_out_frames']} held-out frames at "
        f"{data['image_size']} px -> latents {'x'.join(map(str, data['latent_shape']))}, {data['captions']} captions",
        f"{'phase':<8}{'steps':>7}{'stopped by':>13}{'steps/s':>9}{'first loss':>12}{'last loss':>11}{'seconds':>9}",
    ]
    for name, phase, key in (("vae", v, "mse"), ("unet", u, "loss")):
        first = phase["first_10pct"][key] if phase["first_10pct"] else float("nan")
        last = phase["last_10pct"][key] if phase["last_10pct"] else float("nan")
        sps = phase["steps_per_s"] if phase["steps_per_s"] is not None else float("nan")
        lines.append(
            f"{name:<8}{phase['steps']:>7}{phase['stopped_by']:>13}{sps:>9.3f}{first:>12.4f}{last:>11.4f}"
            f"{phase['seconds']:>9.1f}"
        )
    lines.append(
        f"held-out reconstruction MSE on [-1, 1]: {h['recon_mse']:.5f} (mean-frame baseline {h['mean_frame_mse']:.5f}); "
        f"scaling_factor {report['latents']['scaling_factor']:.4f}"
    )
    lines.append(
        f"held-out denoising loss (eps MSE) over {h['frames']} frames; shipped: {d['shipped']} weights"
    )
    rows = [("teacher_ema", "teacher (EMA)"), ("teacher_raw", "teacher (raw)"),
            ("teacher_shuffled_captions", "wrong caption"), ("random_unet", "random U-Net")]  # fmt: skip
    lines.append(f"  {'t':<16}" + "".join(f"{t:>9}" for t in d["timesteps"]))
    for key, label in rows:
        if key in d:
            lines.append(f"  {label:<16}" + "".join(f"{x:>9.4f}" for x in d[key]))
    if "held_out_curve" in v:
        span = lambda c: f"{c[0][-1]:.4f} (step {c[0][0]}) -> {c[-1][-1]:.4f} (step {c[-1][0]})"  # noqa: E731
        lines.append(
            f"held-out curves every {v['held_out_every']} steps ({HELD_OUT_PNG}): VAE recon MSE "
            f"{span(v['held_out_curve'])}; U-Net mean eps MSE, raw {span(u['held_out_curve'])}, "
            f"EMA {span(u['held_out_curve_ema'])}"
        )
    lines.append("wall time (s): " + ", ".join(f"{k} {x:.1f}" for k, x in report["wall_time_s"].items()))
    return "\n".join(lines)
