"""Kind `sensitivity` (paper Sec. 4.1, Fig. 3): can a feature tell apart points of one object?

Five surface points of the manipulated object (the same five, by identity, in two scenes: layout
episodes `episodes[0]` and `episodes[1]`) are sampled from the MuJoCo geometry, kept only where
visible in both scenes, and spread out by farthest-point sampling in the first scene's pixels.
Each point's feature is bilinearly sampled from every map (and the fused S2-FPN map), and the
pairwise cosine matrices are formed within each scene and across the two scenes.

Metrics per map:
    intra_similarity   mean off-diagonal cosine within a scene (mean of both scenes): the paper's
                       "mean intra-object similarity"; lower = more locally discriminative
    cross_same         mean cosine of the same point across scenes (diagonal of the cross matrix)
    cross_other        mean cosine of different points across scenes (off-diagonal)
    margin             cross_same - cross_other: the same point is more like itself than like its
                       neighbours even in another layout (> 0 is correspondence, not mere contrast)
The matrices themselves are kept in "matrices" (lists) for the plot.
"""

from __future__ import annotations

import numpy as np
import torch

from robot_dift.diagnose import metrics
from robot_dift.diagnose.config import DiagnoseConfig, finish_encoder, log, new_result
from robot_dift.diagnose.features import FeatureSource
from robot_dift.diagnose.groundtruth import Scene
from robot_dift.sim.instructions import METAWORLD_INSTRUCTIONS

KIND = "sensitivity"
HEADLINE = ("intra_similarity", "cross_same", "cross_other", "margin")


def farthest_points(px: np.ndarray, k: int) -> np.ndarray:
    """Indices of k points spread out by greedy farthest-point sampling, starting at index 0."""
    chosen = [0]
    dist = np.linalg.norm(px - px[0], axis=1)
    for _ in range(1, min(k, len(px))):
        nxt = int(np.argmax(dist))
        chosen.append(nxt)
        dist = np.minimum(dist, np.linalg.norm(px - px[nxt], axis=1))
    return np.asarray(chosen)


def scene_points(task: str, config: DiagnoseConfig) -> dict:
    """The two frames, the chosen points' pixels in each, and the ground-truth record."""
    if len(config.episodes) < 2:
        raise ValueError(f"sensitivity compares two scenes; give >= 2 episodes, got {config.episodes}")
    cam, frames, pixels, records = config.camera, [], [], []
    scenes = [Scene(task, config.size, ep, config.split, config.layout_seed) for ep in config.episodes[:2]]
    try:
        candidates = scenes[0].sample_surface(max(400, 40 * config.sensitivity_points), config.seed)
        both = np.ones(len(candidates), dtype=bool)
        for sc in scenes:
            sc.require_visible(cam)
            both &= sc.visible(cam, candidates)
        if both.sum() < 2:
            raise ValueError(
                f"only {int(both.sum())} surface points of {scenes[0].body_name!r} ({task!r}) are visible from "
                f"{cam!r} in both layouts {config.episodes[:2]}; try another camera or episodes"
            )
        common = candidates.subset(np.flatnonzero(both))
        px0 = scenes[0].project(cam, scenes[0].world(common))
        pts = common.subset(farthest_points(px0, config.sensitivity_points))
        for sc in scenes:
            frames.append(sc.render(cam))
            pixels.append(sc.project(cam, sc.world(pts)))
            records.append(sc.describe())
    finally:
        for sc in scenes:
            sc.close()
    return {"frames": np.stack(frames), "pixels": np.stack(pixels), "scenes": records, "n_points": len(pts)}


def point_metrics(feats: torch.Tensor) -> dict:
    """feats (2 scenes, P, C) -> the metrics and matrices of one map."""
    within = [metrics.cosine_matrix(feats[i]) for i in range(2)]
    cross = metrics.cosine_matrix(feats[0], feats[1])
    same = float(cross.diagonal().mean())
    other = metrics.mean_off_diagonal(cross)
    return {
        "intra_similarity": float(np.mean([metrics.mean_off_diagonal(w) for w in within])),
        "cross_same": same,
        "cross_other": other,
        "margin": same - other,
        "matrices": {
            "scene_a": within[0].tolist(),
            "scene_b": within[1].tolist(),
            "across": cross.tolist(),
        },
    }


def run(sources: list[FeatureSource], config: DiagnoseConfig) -> dict:
    result = new_result(KIND, config, sources)
    for task in config.tasks:
        log(
            KIND,
            f"{task}: sampling {config.sensitivity_points} points visible in layouts {config.episodes[:2]}",
        )
        gt = scene_points(task, config)
        result["ground_truth"][task] = {
            "scenes": gt["scenes"],
            "n_points": gt["n_points"],
            "pixels": gt["pixels"].tolist(),
            "_frames": gt["frames"],
        }
        texts = [METAWORLD_INSTRUCTIONS[task]] * 2
        h, w = gt["frames"].shape[1:3]
        for source in sources:
            log(KIND, f"{task}: {source.name}")
            maps = source(gt["frames"], texts)
            result["encoders"][source.name]["tasks"][task] = {
                "maps": {
                    name: point_metrics(metrics.sample_points(fmap, gt["pixels"], (h, w)))
                    for name, fmap in maps.items()
                }
            }
    for entry in result["encoders"].values():
        finish_encoder(entry)
        first = entry["tasks"][config.tasks[0]]["maps"]
        entry["matrices"] = first[entry["primary_map"]]["matrices"]  # the primary map's, first task
    return result


def plot(result: dict, path) -> None:
    import matplotlib  # lazy: heavy dependency (matplotlib), plotting only

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # lazy: heavy dependency (matplotlib), plotting only

    task = result["config"]["tasks"][0]
    gt = result["ground_truth"][task]
    names = list(result["encoders"])
    frames = gt.get("_frames")
    fig, axes = plt.subplots(len(names) + 1, 3, figsize=(8.4, 2.8 * (len(names) + 1)), squeeze=False)
    for j in range(2):
        ax = axes[0, j]
        if frames is not None:
            ax.imshow(frames[j])
        px = np.asarray(gt["pixels"][j])
        ax.scatter(px[:, 0], px[:, 1], s=14, c="yellow", edgecolors="black", linewidths=0.5)
        for k, (u, v) in enumerate(px):
            ax.annotate(str(k), (u, v), color="white", fontsize=7, xytext=(3, 3), textcoords="offset points")
        ax.set_title(f"{task} scene {'ab'[j]} (episode {gt['scenes'][j]['episode']})", fontsize=7)
        ax.axis("off")
    axes[0, 2].axis("off")
    for i, name in enumerate(names, start=1):
        entry = result["encoders"][name]
        mats = entry["tasks"][task]["maps"][entry["primary_map"]]["matrices"]
        for j, key in enumerate(("scene_a", "scene_b", "across")):
            ax = axes[i, j]
            im = ax.imshow(np.asarray(mats[key]), vmin=-1, vmax=1, cmap="coolwarm")
            ax.set_title(f"{name} [{entry['primary_map']}] {key}", fontsize=7)
            ax.set_xticks([])
            ax.set_yticks([])
        axes[i, 0].set_ylabel(f"intra {entry.get('intra_similarity', float('nan')):.2f}", fontsize=7)
        fig.colorbar(im, ax=axes[i, 2], fraction=0.046)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
