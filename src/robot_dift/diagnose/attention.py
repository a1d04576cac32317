"""Kind `attention` (paper Fig. S7): where does the language readout look?

For every task x layout frame, a source with a language readout returns its cross-attention map
(mean over heads and text queries, on the fused grid, summing to 1). The PNG is a grid: frames in
rows, the frame itself then one overlay per encoder in columns. Sources without a readout
(pixels, random, a bare backbone) get a "no attention" column and a note, never a silent gap.

Metrics (the simulator's object mask, area-downsampled to the attention grid):
    object_mass   attention mass on the object's cells
    object_area   the object's share of the image
    object_lift   object_mass / object_area (1 = no preference for the object)
    entropy_norm  attention entropy / log(h w) (1 = uniform)
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F

from robot_dift.diagnose import metrics
from robot_dift.diagnose.config import DiagnoseConfig, log, mean_metrics, new_result
from robot_dift.diagnose.features import FeatureSource
from robot_dift.diagnose.groundtruth import Scene
from robot_dift.sim.instructions import METAWORLD_INSTRUCTIONS

KIND = "attention"
HEADLINE = ("object_mass", "object_lift", "entropy_norm")


def attention_metrics(att: torch.Tensor, masks: np.ndarray) -> dict:
    """att (N, h, w) summing to 1, masks (N, H, W) bool -> the kind's metrics (means over frames)."""
    h, w = att.shape[-2:]
    cells = F.interpolate(torch.from_numpy(masks).float()[:, None], size=(h, w), mode="area")[
        :, 0
    ]  # (N, h, w)
    p = att / att.flatten(1).sum(1).clamp_min(1e-12)[:, None, None]
    mass = (p * cells).flatten(1).sum(1)
    area = cells.flatten(1).mean(1)
    ent = metrics.spatial_entropy(p)
    return {
        "object_mass": float(mass.mean()),
        "object_area": float(area.mean()),
        "object_lift": float((mass / area.clamp_min(1e-12)).mean()),
        "entropy_norm": float(ent.mean() / math.log(h * w)) if h * w > 1 else float("nan"),
        "resolution": f"{h}x{w}",
    }


def run(sources: list[FeatureSource], config: DiagnoseConfig) -> dict:
    result = new_result(KIND, config, sources)
    frames, masks, texts, records = [], [], [], []
    for task in config.tasks:
        for ep in config.episodes:
            with Scene(task, config.size, ep, config.split, config.layout_seed) as scene:
                frames.append(scene.render(config.camera))
                masks.append(scene.mask(config.camera))
                records.append(scene.describe())
            texts.append(METAWORLD_INSTRUCTIONS[task])
    images, masks_np = np.stack(frames), np.stack(masks)
    result["ground_truth"]["frames"] = records
    maps = {}
    for source in sources:
        entry = result["encoders"][source.name]
        if not source.has_attention:
            entry["notes"].append(f"{source.name} has no language-readout attention: skipped")
            continue
        log(KIND, f"{source.name}: attention of {len(images)} frames")
        att = source.attention(images, texts)  # (N, h, w)
        maps[source.name] = att.numpy()
        per_task = {}
        for task in config.tasks:
            idx = [i for i, r in enumerate(records) if r["task"] == task]
            per_task[task] = attention_metrics(att[idx], masks_np[idx])
        entry["tasks"] = {task: {"maps": {"attention": m}} for task, m in per_task.items()}
        means = mean_metrics(per_task.values())
        entry.update(means)
        entry["maps"] = {"attention": means}
    result["_frames"], result["_attention"], result["_masks"] = images, maps, masks_np
    return result


def plot(result: dict, path) -> None:
    import matplotlib  # lazy: heavy dependency (matplotlib), plotting only

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # lazy: heavy dependency (matplotlib), plotting only

    frames = result.get("_frames")
    if frames is None:
        raise ValueError("the attention plot needs the frames of an in-memory result (run(), not the JSON)")
    att, names = result["_attention"], list(result["encoders"])
    rows, cols = len(frames), 1 + len(names)
    fig, axes = plt.subplots(rows, cols, figsize=(2.2 * cols, 2.2 * rows), squeeze=False)
    records = result["ground_truth"]["frames"]
    for r, frame in enumerate(frames):
        axes[r, 0].imshow(frame)
        axes[r, 0].set_title(f"{records[r]['task']} ep {records[r]['episode']}", fontsize=6)
        for c, name in enumerate(names, start=1):
            ax = axes[r, c]
            ax.imshow(frame)
            if name in att:
                a = torch.from_numpy(att[name][r])[None, None]
                up = F.interpolate(a, size=frame.shape[:2], mode="bilinear", align_corners=False)[
                    0, 0
                ].numpy()
                ax.imshow(up, cmap="jet", alpha=0.5)
                ax.contour(result["_masks"][r], levels=[0.5], colors="white", linewidths=0.5)
            else:
                ax.text(
                    0.5,
                    0.5,
                    "no attention",
                    ha="center",
                    va="center",
                    transform=ax.transAxes,
                    color="white",
                    fontsize=7,
                    bbox={"facecolor": "black", "alpha": 0.6},
                )
            if r == 0:
                ax.set_title(name, fontsize=7)
    for ax in axes.ravel():
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
