"""Kinds `cka`, `entropy`, `energy` (paper appendix "Latent-space diagnostics", Fig. S6).

Frames: every task at every layout in `episodes`, from `camera` (the paper used six held-out
frames). All three kinds read the same frames and features (computed once per process).

cka      linear CKA (centred, Kornblith et al. 2019) between the fused map and each raw map of one
         encoder ("cka_to_fused" per raw map; "cka_to_fused_min" / "_max" at the top), and
         between encoders ("pairs": "A|B" -> primary-vs-primary "cka" and every map pair under
         "maps"). Maps are resized to a common `grid` x `grid` (bilinear, antialiased) so that
         every location of every frame is one example with the same rows on both sides.
entropy  spatial entropy of the channel-energy map e = sum_c f^2 (normalised to a distribution):
         "entropy" (nats, native resolution), "entropy_norm" (/ log(h w), 1 = uniform) and
         "entropy_grid" (on the common grid, comparable across resolutions).
energy   "peak_to_mean" of e (native and "_grid"), and between encoders the "energy_cosine" of
         the flattened energy maps on the common grid ("pairs").
"""

from __future__ import annotations

import math
from itertools import combinations

import numpy as np
import torch

from robot_dift.diagnose import metrics
from robot_dift.diagnose.config import DiagnoseConfig, finish_encoder, log, new_result
from robot_dift.diagnose.features import FUSED, FeatureSource
from robot_dift.diagnose.groundtruth import Scene
from robot_dift.sim.instructions import METAWORLD_INSTRUCTIONS

HEADLINE = {
    "cka": ("cka_to_fused_min", "cka_to_fused_max"),
    "entropy": ("entropy_norm", "entropy_grid"),
    "energy": ("peak_to_mean", "peak_to_mean_grid"),
}

_CACHE: dict[tuple, tuple[np.ndarray, dict]] = {}


def frames_of(config: DiagnoseConfig) -> tuple[np.ndarray, list[str], list[dict]]:
    """(N, H, W, 3) frames, their instructions and scene records: every task x episode."""
    images, texts, records = [], [], []
    for task in config.tasks:
        for ep in config.episodes:
            with Scene(task, config.size, ep, config.split, config.layout_seed) as scene:
                images.append(scene.render(config.camera))
                records.append(scene.describe())
            texts.append(METAWORLD_INSTRUCTIONS[task])
    return np.stack(images), texts, records


def features_of(
    kind: str, source: FeatureSource, config: DiagnoseConfig, images, texts
) -> dict[str, torch.Tensor]:
    key = (
        id(source),
        config.tasks,
        config.episodes,
        config.camera,
        config.size,
        config.split,
        config.layout_seed,
        config.seed,  # stochastic encoders' noise
        config.encoder_noise,
    )
    if key not in _CACHE or _CACHE[key][0] is not source:
        log(kind, f"{source.name}: features of {len(images)} frames")
        _CACHE[key] = (source, source(images, texts))
    else:
        log(kind, f"{source.name}: features of {len(images)} frames (computed by an earlier kind)")
    return _CACHE[key][1]


def clear_cache() -> None:
    """Drop the features shared by cka / entropy / energy."""
    _CACHE.clear()


def _per_encoder(
    kind: str, source: FeatureSource, feats: dict[str, torch.Tensor], config: DiagnoseConfig
) -> dict:
    maps = {}
    for name, fmap in feats.items():
        e = metrics.channel_energy(fmap)  # (N, h, w)
        eg = metrics.channel_energy(metrics.resize_map(fmap, config.grid))
        row: dict = {"resolution": f"{fmap.shape[-2]}x{fmap.shape[-1]}", "channels": int(fmap.shape[1])}
        if kind == "entropy":
            ent = metrics.spatial_entropy(e)
            row.update(
                entropy=float(ent.mean()),
                entropy_norm=float(ent.mean() / math.log(e[0].numel())) if e[0].numel() > 1 else float("nan"),
                entropy_grid=float(metrics.spatial_entropy(eg).mean()),
                entropy_max_grid=math.log(config.grid**2),
            )
        elif kind == "energy":
            row.update(
                peak_to_mean=float(metrics.peak_to_mean(e).mean()),
                peak_to_mean_grid=float(metrics.peak_to_mean(eg).mean()),
            )
        elif kind == "cka" and FUSED in feats and name != FUSED:
            row["cka_to_fused"] = metrics.map_cka(fmap, feats[FUSED], config.grid)
        maps[name] = row
    return maps


def _pairs(kind: str, sources, all_feats, config: DiagnoseConfig) -> dict:
    out = {}
    for a, b in combinations(sources, 2):
        fa, fb = all_feats[a.name], all_feats[b.name]
        entry: dict = {"maps": {}}
        for ma in fa:
            for mb in fb:
                if kind == "cka":
                    val = metrics.map_cka(fa[ma], fb[mb], config.grid)
                else:
                    ea, eb = metrics.channel_energy(fa[ma]), metrics.channel_energy(fb[mb])
                    val = float(metrics.energy_cosine(ea, eb, config.grid).mean())
                entry["maps"][f"{ma}|{mb}"] = {kind if kind == "cka" else "energy_cosine": val}
        key = "cka" if kind == "cka" else "energy_cosine"
        entry[key] = entry["maps"][f"{a.primary}|{b.primary}"][key]
        out[f"{a.name}|{b.name}"] = entry
    return out


def run_kind(kind: str, sources: list[FeatureSource], config: DiagnoseConfig) -> dict:
    result = new_result(kind, config, sources)
    log(kind, f"rendering {len(config.tasks) * len(config.episodes)} frames")
    images, texts, records = frames_of(config)
    result["ground_truth"]["frames"] = records
    all_feats = {}
    for source in sources:
        feats = features_of(kind, source, config, images, texts)
        entry = result["encoders"][source.name]
        entry["tasks"]["all"] = {"maps": _per_encoder(kind, source, feats, config)}
        if kind == "cka" and not source.has_fused:
            entry["notes"].append(f"{source.name} has no fused map: no within-encoder CKA")
        finish_encoder(entry)
        if kind == "cka":
            vals = [m["cka_to_fused"] for m in entry["maps"].values() if "cka_to_fused" in m]
            if vals:
                entry.update(cka_to_fused_min=min(vals), cka_to_fused_max=max(vals))
        all_feats[source.name] = feats
        entry["_energy"] = {n: metrics.channel_energy(f[:1])[0].numpy() for n, f in feats.items()}
    if kind in ("cka", "energy") and len(sources) > 1:
        result["pairs"] = _pairs(kind, sources, all_feats, config)
    result["_frames"] = images
    return result


def run_cka(sources, config):
    return run_kind("cka", sources, config)


def run_entropy(sources, config):
    return run_kind("entropy", sources, config)


def run_energy(sources, config):
    return run_kind("energy", sources, config)


def plot(result: dict, path) -> None:
    import matplotlib  # lazy: heavy dependency (matplotlib), plotting only

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # lazy: heavy dependency (matplotlib), plotting only

    kind = result["kind"]
    names = list(result["encoders"])
    n_maps = max(len(result["encoders"][n]["maps"]) for n in names)
    frames = result.get("_frames")
    cols = n_maps + 1
    fig, axes = plt.subplots(
        len(names) + 1, cols, figsize=(2.3 * cols, 2.3 * (len(names) + 1)), squeeze=False
    )
    for ax in axes.ravel():
        ax.axis("off")
    if frames is not None:
        axes[0, 0].imshow(frames[0])
        axes[0, 0].set_title("frame 0", fontsize=7)
    metric = {"cka": "cka_to_fused", "entropy": "entropy_norm", "energy": "peak_to_mean"}[kind]
    for i, name in enumerate(names, start=1):
        entry = result["encoders"][name]
        axes[i, 0].text(0.0, 0.5, name, fontsize=8, transform=axes[i, 0].transAxes)
        for j, (m, row) in enumerate(entry["maps"].items(), start=1):
            energy = entry.get("_energy", {}).get(m)
            ax = axes[i, j]
            if energy is not None:
                ax.imshow(energy, cmap="magma")
            val = row.get(metric)
            ax.set_title(f"{m} {row['resolution']}\n{metric} {val:.3f}" if val is not None else m, fontsize=6)
    pairs = result.get("pairs")
    if pairs:
        ax = axes[0, 1]
        ax.axis("on")
        key = "cka" if kind == "cka" else "energy_cosine"
        mat = np.eye(len(names))
        for p, entry in pairs.items():
            a, b = p.split("|")
            mat[names.index(a), names.index(b)] = mat[names.index(b), names.index(a)] = entry[key]
        ax.imshow(mat, vmin=0, vmax=1, cmap="viridis")
        ax.set_xticks(range(len(names)), names, fontsize=5, rotation=45)
        ax.set_yticks(range(len(names)), names, fontsize=5)
        ax.set_title(f"{key} (primary maps)", fontsize=6)
        for (r, c), v in np.ndenumerate(mat):
            ax.text(c, r, f"{v:.2f}", ha="center", va="center", fontsize=5, color="white")
    fig.suptitle(f"{kind}: channel-energy maps of frame 0", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
