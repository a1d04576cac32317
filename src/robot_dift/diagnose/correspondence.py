"""Kind `correspondence`: do features find the same object-surface point in another frame? (PCK vs ground truth)

Visible object-surface points of a source frame are matched into a target frame by nearest-neighbour
cosine: each map is bilinearly upsampled to the image (align_corners=False) and the target pixel
centre with the most similar feature wins. The error is measured against the point's true
projection in the target frame, in pixels of the rendered image; PCK@t is the fraction within t px.
Only points visible in both frames are scored.

Frame pairs (`DiagnoseConfig.pairs`):
    moved   same camera, the object's root moved by `move_mm` and turned `move_deg` about world z
    camera  the same instant seen by `pair_camera`
    time    frames t and t + `time_stride` of the scripted expert's rollout, at the steps where the
            object moves most in the image (`time_pairs` of them)

`ground_truth[task][pair]` records, beside the points, the PCK of the no-motion guess (target =
source pixel): a static object makes a "time" pair trivial, and this row says so.

Metrics per map: pck@1, pck@2, pck@4 (all pairs pooled), median_error_px, n_points, and the same
prefixed by the pair type ("moved.pck@1", ...). The encoder's top level repeats its primary map's.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from robot_dift.diagnose import metrics
from robot_dift.diagnose.config import DiagnoseConfig, finish_encoder, log, new_result
from robot_dift.diagnose.features import FeatureSource
from robot_dift.diagnose.groundtruth import Scene
from robot_dift.sim.instructions import METAWORLD_INSTRUCTIONS

KIND = "correspondence"
HEADLINE = ("pck@1", "pck@2", "pck@4", "median_error_px")
THRESHOLDS = (1, 2, 4)


@dataclass
class FramePair:
    pair: str  # moved | camera | time
    task: str
    source: np.ndarray  # (H, W, 3) uint8
    target: np.ndarray  # (H, W, 3) uint8
    source_px: np.ndarray  # (P, 2) true (column, row) in the source frame
    target_px: np.ndarray  # (P, 2) true (column, row) in the target frame (NaN where not visible)
    valid: np.ndarray  # (P,) visible in both frames
    info: dict


def _pair(scene: Scene, pair: str, camera: str, pts, target_camera: str, source_img, info) -> FramePair:
    """Close a pair whose target state is the scene's current state."""
    target_img = scene.render(target_camera)
    valid = scene.visible(target_camera, pts)
    target_px = scene.project(target_camera, scene.world(pts))
    return FramePair(pair, scene.task, source_img, target_img, info.pop("source_px"), target_px, valid, info)


def make_pairs(scene: Scene, config: DiagnoseConfig) -> list[FramePair]:
    """The frame pairs of one scene, reproducible from the config (points from `config.seed`)."""
    cam = config.camera
    scene.require_visible(cam)
    out: list[FramePair] = []
    if "moved" in config.pairs or "camera" in config.pairs:
        pts = scene.sample_visible(cam, config.points, config.seed)
        source_img = scene.render(cam)
        source_px = scene.project(cam, scene.world(pts))
        if "moved" in config.pairs:
            with (
                scene.translate(np.asarray(config.move_mm) / 1000.0),
                scene.rotate((0, 0, 1), config.move_deg),
            ):
                info = {"source_px": source_px, "move_mm": list(config.move_mm), "move_deg": config.move_deg}
                out.append(_pair(scene, "moved", cam, pts, cam, source_img, info))
        if "camera" in config.pairs:
            scene.require_visible(config.pair_camera)
            info = {"source_px": source_px, "target_camera": config.pair_camera}
            out.append(_pair(scene, "camera", cam, pts, config.pair_camera, source_img, info))
    if "time" in config.pairs:
        out.extend(_time_pairs(scene, config))
    for p in out:
        moved = np.linalg.norm(p.target_px - p.source_px, axis=1)[p.valid]
        p.info.update(
            n_points=len(p.valid),
            n_visible_both=int(p.valid.sum()),
            motion_px=float(np.median(moved)) if len(moved) else float("nan"),
        )
        if p.valid.any() and p.pair != "camera":  # the no-motion guess; meaningless across cameras
            ident = metrics.pck(p.source_px[p.valid], p.target_px[p.valid], THRESHOLDS)
            p.info.update({f"identity_{k}": ident[k] for k in ident if k.startswith("pck@")})
    return out


def _time_pairs(scene: Scene, config: DiagnoseConfig) -> list[FramePair]:
    cam, stride = config.camera, config.time_stride
    states = scene.expert_rollout(config.demo_steps)
    probe = scene.sample_surface(200, config.seed + 1)  # for ranking steps by object motion
    px = []
    for s in states:
        scene.set_state(s)
        px.append(scene.project(cam, scene.world(probe)))
    px = np.stack(px)  # (T + 1, 200, 2)
    motion = np.nanmedian(np.linalg.norm(px[stride:] - px[:-stride], axis=-1), axis=1)  # (T + 1 - stride,)
    order = np.argsort(-np.nan_to_num(motion, nan=-1.0), kind="stable")
    out = []
    for t in order[: config.time_pairs]:
        scene.set_state(states[t])
        try:
            pts = scene.sample_visible(cam, config.points, config.seed)
        except ValueError:
            continue  # the hand hides the object at this step
        source_img = scene.render(cam)
        info = {"source_px": scene.project(cam, scene.world(pts)), "t": int(t), "stride": stride}
        scene.set_state(states[t + stride])
        out.append(_pair(scene, "time", cam, pts, cam, source_img, info))
    scene.set_state(states[0])
    if not out:
        raise ValueError(
            f"no expert step of {scene.task!r} shows the object to {cam!r}; cannot build time pairs"
        )
    return out


def match_pair(
    maps: dict[str, torch.Tensor], i_src: int, i_tgt: int, pair: FramePair
) -> dict[str, np.ndarray]:
    """{map: (P, 2) matched target pixels} for the pair's source points (valid ones; others NaN)."""
    h, w = pair.source.shape[:2]
    out = {}
    for name, fmap in maps.items():
        matched = np.full((len(pair.valid), 2), np.nan)
        idx = np.flatnonzero(pair.valid)
        if len(idx):
            query = metrics.sample_points(fmap[i_src : i_src + 1], pair.source_px[idx][None], (h, w))[
                0
            ]  # (P, C)
            m, _ = metrics.nn_match(query, fmap[i_tgt], (h, w))
            matched[idx] = m.numpy()
        out[name] = matched
    return out


def _score(pairs: list[FramePair], matches: list[dict[str, np.ndarray]], name: str) -> dict:
    row: dict = {}
    groups = {"": list(range(len(pairs)))}
    for i, p in enumerate(pairs):
        groups.setdefault(p.pair + ".", []).append(i)
    for prefix, idx in groups.items():
        pred = np.concatenate([matches[i][name][pairs[i].valid] for i in idx])
        true = np.concatenate([pairs[i].target_px[pairs[i].valid] for i in idx])
        if len(pred):
            row.update({prefix + k: v for k, v in metrics.pck(pred, true, THRESHOLDS).items()})
    return row


def run(sources: list[FeatureSource], config: DiagnoseConfig) -> dict:
    result = new_result(KIND, config, sources)
    figure = []
    for task in config.tasks:
        with Scene(task, config.size, config.episodes[0], config.split, config.layout_seed) as scene:
            log(KIND, f"{task}: building frame pairs ({', '.join(config.pairs)})")
            pairs = make_pairs(scene, config)
            result["ground_truth"][task] = {
                "scene": scene.describe(),
                "pairs": [{"pair": p.pair, **p.info} for p in pairs],
            }
        images = np.stack([img for p in pairs for img in (p.source, p.target)])  # (2 n_pairs, H, W, 3)
        texts = [METAWORLD_INSTRUCTIONS[task]] * len(images)
        all_matches = {}
        for source in sources:
            log(KIND, f"{task}: {source.name} ({len(images)} frames)")
            maps = source(images, texts)
            matches = [match_pair(maps, 2 * i, 2 * i + 1, p) for i, p in enumerate(pairs)]
            result["encoders"][source.name]["tasks"][task] = {
                "maps": {name: _score(pairs, matches, name) for name in maps}
            }
            all_matches[source.name] = [m[source.primary] for m in matches]
        if task == config.tasks[0]:
            seen = set()
            for i, p in enumerate(pairs):
                if p.pair not in seen:
                    seen.add(p.pair)
                    figure.append((p, {name: m[i] for name, m in all_matches.items()}))
    for entry in result["encoders"].values():
        finish_encoder(entry)
    result["_figure"] = figure
    return result


def plot(result: dict, path) -> None:
    import matplotlib  # lazy: heavy dependency (matplotlib), plotting only

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # lazy: heavy dependency (matplotlib), plotting only

    figure = result.get("_figure", [])
    names = list(result["encoders"])
    cols = 1 + len(names)
    rows = len(figure) + 1
    fig, axes = plt.subplots(rows, cols, figsize=(2.8 * cols, 2.8 * rows), squeeze=False)
    for r, (pair, matched) in enumerate(figure):
        v = pair.valid
        ax = axes[r, 0]
        ax.imshow(pair.source)
        ax.scatter(pair.source_px[v, 0], pair.source_px[v, 1], s=6, c="yellow")
        ax.set_title(f"{pair.task}\n{pair.pair}: source ({int(v.sum())} pts)", fontsize=7)
        for c, name in enumerate(names, start=1):
            ax = axes[r, c]
            ax.imshow(pair.target)
            m = matched[name]
            ax.scatter(pair.target_px[v, 0], pair.target_px[v, 1], s=6, c="lime", label="true")
            ax.scatter(m[v, 0], m[v, 1], s=6, c="red", marker="x", label="matched")
            for a, b in zip(pair.target_px[v], m[v], strict=True):
                ax.plot([a[0], b[0]], [a[1], b[1]], c="red", lw=0.4)
            err = np.linalg.norm(m[v] - pair.target_px[v], axis=1)
            ax.set_title(
                f"{name} [{result['encoders'][name]['primary_map']}]\npck@2 {np.mean(err <= 2):.2f}",
                fontsize=7,
            )
        if r == 0:
            axes[r, 1].legend(fontsize=6, loc="lower right")
    for ax in axes[:-1].ravel():
        ax.axis("off")
    for ax in axes[-1, 1:]:
        ax.axis("off")
    ax = axes[-1, 0]
    ax.set_position([0.08, 0.03, 0.88, 0.8 / rows])
    width = 0.8 / max(1, len(THRESHOLDS))
    for k, t in enumerate(THRESHOLDS):
        vals = [result["encoders"][n].get(f"pck@{t}", np.nan) for n in names]
        ax.bar(np.arange(len(names)) + k * width, vals, width, label=f"PCK@{t}px")
    ax.set_xticks(np.arange(len(names)) + width, names, fontsize=7)
    ax.set_ylim(0, 1)
    ax.set_ylabel("PCK (primary map)", fontsize=7)
    ax.legend(fontsize=6)
    fig.savefig(path, dpi=110)
    plt.close(fig)
