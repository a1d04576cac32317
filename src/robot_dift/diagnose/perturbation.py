"""Kind `perturbation`: do features change where, and as much as, the object moves?

The object's root body is moved by each of `perturb_mm` along world x, y, z and turned by each of
`perturb_deg` about them; its own slide / hinge joint (button travel, drawer slide, door hinge),
when it has one, is displaced by `perturb_mm` (slide) or `perturb_deg` (hinge). For every case:

    obj_change  relative L2 change of the map on the moving part's pixels (the union of its mask
                before and after, area-downsampled to the map's grid as per-cell weights)
    bg_change   the same on every other cell

reported per map as "obj_change@5mm" / "bg_change@5mm" (mean over the three axes), "@2deg" for
rotations and "joint_obj_change@5mm" (or "@2deg") for the joint. Ground truth records, per case,
how far the object's visible surface points moved in the image ("motion_px", median) and flags
`subpixel` cases: a 1 mm move seen from a corner camera at 128 px is ~0.07 px, so a small change
there is no feature failure.

Linear probes (closed-form ridge, ridge strength by leave-one-out on the training part, 75 / 25
split): `probe_samples` random translations, uniform in [-probe_max_mm, probe_max_mm]^3, are
rendered; each map is pooled onto a `probe_grid` x `probe_grid` grid over a window around the
object (its reference mask's bounding box grown by the largest motion) and the offset (mm) is
regressed: "probe_error_mm" (held-out mean Euclidean error), "probe_chance_mm" (predicting the
training mean), "probe_r2". The joint gets the same with displacements in [0, probe_max_mm] or
[0, probe_max_deg]: "joint_probe_error" in mm or degrees ("joint_unit").
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from robot_dift.diagnose import metrics
from robot_dift.diagnose.config import DiagnoseConfig, finish_encoder, log, new_result
from robot_dift.diagnose.features import FeatureSource
from robot_dift.diagnose.groundtruth import Scene
from robot_dift.sim.instructions import METAWORLD_INSTRUCTIONS

KIND = "perturbation"
HEADLINE = (
    "obj_change@5mm",
    "bg_change@5mm",
    "obj_change@2deg",
    "probe_error_mm",
    "probe_chance_mm",
    "joint_probe_error",
)
AXES = {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0)}
SUBPIXEL = 1.0  # a case whose median motion is below this many pixels is flagged "subpixel"


def _cases(scene: Scene, config: DiagnoseConfig) -> list[dict]:
    cases = []
    for axis, vec in AXES.items():
        for mm in config.perturb_mm:
            cases.append(
                {
                    "name": f"t{axis}:{mm:g}mm",
                    "group": f"{mm:g}mm",
                    "op": "translate",
                    "axis": vec,
                    "amount": mm,
                }
            )
    for axis, vec in AXES.items():
        for deg in config.perturb_deg:
            cases.append(
                {
                    "name": f"r{axis}:{deg:g}deg",
                    "group": f"{deg:g}deg",
                    "op": "rotate",
                    "axis": vec,
                    "amount": deg,
                }
            )
    try:
        kind = scene.joint_kind()
    except ValueError:
        return cases
    amounts, unit = (config.perturb_mm, "mm") if kind == "slide" else (config.perturb_deg, "deg")
    for a in amounts:
        cases.append(
            {
                "name": f"joint:{a:g}{unit}",
                "group": f"joint@{a:g}{unit}",
                "op": "joint",
                "amount": a,
                "unit": unit,
            }
        )
    return cases


def _apply(scene: Scene, case: dict):
    if case["op"] == "translate":
        return scene.translate(np.asarray(case["axis"]) * case["amount"] / 1000.0)
    if case["op"] == "rotate":
        return scene.rotate(case["axis"], case["amount"])
    to_si = 1e-3 if case["unit"] == "mm" else np.pi / 180
    return scene.move_joint(scene.joint_step(case["amount"] * to_si))


def _window(mask: np.ndarray, grow_px: float, size: int) -> tuple[float, float, float, float]:
    """(col0, row0, col1, row1) pixel window around a mask, grown by grow_px + 2 px, at least 8 px a side."""
    rows, cols = np.nonzero(mask)
    g = grow_px + 2
    c0, c1 = cols.min() - g, cols.max() + 1 + g
    r0, r1 = rows.min() - g, rows.max() + 1 + g
    pad_c, pad_r = max(0.0, (8 - (c1 - c0)) / 2), max(0.0, (8 - (r1 - r0)) / 2)
    c0, c1, r0, r1 = c0 - pad_c, c1 + pad_c, r0 - pad_r, r1 + pad_r
    return float(max(0, c0)), float(max(0, r0)), float(min(size, c1)), float(min(size, r1))


def window_features(fmap: torch.Tensor, window, grid: int, image_hw, oversample: int = 4) -> torch.Tensor:
    """(N, C, h, w) -> (N, C * grid^2): the map averaged over grid x grid cells of a pixel window."""
    c0, r0, c1, r1 = window
    k = grid * oversample
    cols = c0 + (torch.arange(k) + 0.5) * (c1 - c0) / k
    rows = r0 + (torch.arange(k) + 0.5) * (r1 - r0) / k
    rr, cc = torch.meshgrid(rows, cols, indexing="ij")
    pts = torch.stack([cc.reshape(-1), rr.reshape(-1)], 1)[None].expand(len(fmap), -1, -1)  # (N, k^2, 2)
    samples = metrics.sample_points(fmap, pts, image_hw)  # (N, k^2, C)
    samples = samples.permute(0, 2, 1).reshape(len(fmap), -1, k, k)
    return F.avg_pool2d(samples, oversample).flatten(1)  # (N, C grid^2)


def _cells(mask: np.ndarray, hw) -> torch.Tensor:
    return F.interpolate(torch.from_numpy(mask).float()[:, None], size=tuple(hw), mode="area")[:, 0]


def _probe_set(scene: Scene, config: DiagnoseConfig, joint: bool, rng: np.random.Generator):
    """Frames and targets of one probe data set (translations in mm, or joint displacements)."""
    n = config.probe_samples
    frames, targets = [], []
    if joint:
        unit = "mm" if scene.joint_kind() == "slide" else "deg"
        top = config.probe_max_mm if unit == "mm" else config.probe_max_deg
        to_si = 1e-3 if unit == "mm" else np.pi / 180
        sign = np.sign(scene.joint_step(top * to_si))
        for a in rng.uniform(0, top, size=n):
            with scene.move_joint(sign * a * to_si):
                frames.append(scene.render(config.camera))
            targets.append([a])
        return np.stack(frames), np.asarray(targets), unit
    for off in rng.uniform(-config.probe_max_mm, config.probe_max_mm, size=(n, 3)):
        with scene.translate(off / 1000.0):
            frames.append(scene.render(config.camera))
        targets.append(off)
    return np.stack(frames), np.asarray(targets), "mm"


def run(sources: list[FeatureSource], config: DiagnoseConfig) -> dict:
    result = new_result(KIND, config, sources)
    cam = config.camera
    figure = {}
    for task in config.tasks:
        with Scene(task, config.size, config.episodes[0], config.split, config.layout_seed) as scene:
            scene.require_visible(cam)
            pts = scene.sample_visible(cam, 200, config.seed)
            ref_px = scene.project(cam, scene.world(pts))
            ref_frame = scene.render(cam)
            ref_masks = {"rigid": scene.mask(cam, scene.root_geoms), "joint": scene.mask(cam, scene.geoms)}
            cases = _cases(scene, config)
            log(KIND, f"{task}: rendering {len(cases)} perturbations")
            frames, gt_cases = [ref_frame], {}
            for case in cases:
                part = "joint" if case["op"] == "joint" else "rigid"
                with _apply(scene, case):
                    frames.append(scene.render(cam))
                    after = scene.mask(cam, scene.geoms if part == "joint" else scene.root_geoms)
                    moved = np.linalg.norm(scene.project(cam, scene.world(pts)) - ref_px, axis=1)
                case["mask"] = ref_masks[part] | after
                motion = float(np.nanmedian(moved))
                gt_cases[case["name"]] = {
                    "amount": case["amount"],
                    "unit": case.get("unit", "mm" if case["op"] == "translate" else "deg"),
                    "motion_px": motion,
                    "subpixel": motion < SUBPIXEL,
                    "moving_pixels": int(case["mask"].sum()),
                }
            trans = [gt_cases[c["name"]]["motion_px"] / c["amount"] for c in cases if c["op"] == "translate"]
            px_per_mm = float(np.mean(trans)) if trans else float("nan")
            rng = np.random.default_rng(config.seed)
            log(KIND, f"{task}: rendering {config.probe_samples} probe frames")
            probe_frames, probe_y, _ = _probe_set(scene, config, False, rng)
            probe_window = _window(
                ref_masks["rigid"], px_per_mm * config.probe_max_mm * np.sqrt(3), config.size
            )
            joint_probe = None
            if any(c["op"] == "joint" for c in cases):
                jf, jy, unit = _probe_set(scene, config, True, rng)
                joint_grow = max(gt_cases[c["name"]]["motion_px"] for c in cases if c["op"] == "joint")
                grow = (
                    joint_grow
                    * max(config.probe_max_mm, config.probe_max_deg)
                    / max(config.perturb_mm + config.perturb_deg)
                )
                joint_probe = (jf, jy, unit, _window(ref_masks["joint"], grow, config.size))
            result["ground_truth"][task] = {
                "scene": scene.describe(),
                "camera": cam,
                "px_per_mm": px_per_mm,
                "cases": gt_cases,
                "probe_window": list(probe_window),
                "joint_unit": joint_probe[2] if joint_probe else None,
            }
        images = np.stack(frames)
        texts = [METAWORLD_INSTRUCTIONS[task]] * len(images)
        n_train = int(round(0.75 * config.probe_samples))
        for source in sources:
            log(
                KIND,
                f"{task}: {source.name} ({len(images)} + {config.probe_samples * (2 if joint_probe else 1)} frames)",
            )
            feats = source(images, texts)
            pf = source(probe_frames, [texts[0]] * len(probe_frames))
            jfeat = source(joint_probe[0], [texts[0]] * len(joint_probe[0])) if joint_probe else None
            maps = {}
            for name, fmap in feats.items():
                row: dict = {}
                per_group: dict[str, list] = {}
                for i, case in enumerate(cases, start=1):
                    w = _cells(case["mask"][None], fmap.shape[-2:])
                    obj = metrics.relative_change(fmap[:1], fmap[i : i + 1], w)
                    bg = metrics.relative_change(fmap[:1], fmap[i : i + 1], 1 - w)
                    prefix = "joint_" if case["op"] == "joint" else ""
                    group = case["group"].removeprefix("joint@")
                    per_group.setdefault(f"{prefix}obj_change@{group}", []).append(obj)
                    per_group.setdefault(f"{prefix}bg_change@{group}", []).append(bg)
                row.update({k: float(np.mean(v)) for k, v in per_group.items()})
                x = window_features(pf[name], probe_window, config.probe_grid, (config.size, config.size))
                probe = metrics.ridge_probe(
                    x[:n_train],
                    torch.from_numpy(probe_y[:n_train]),
                    x[n_train:],
                    torch.from_numpy(probe_y[n_train:]),
                )
                row.update(
                    probe_error_mm=probe["error"], probe_chance_mm=probe["chance_error"], probe_r2=probe["r2"]
                )
                if joint_probe:
                    _, jy, unit, jwin = joint_probe
                    xj = window_features(jfeat[name], jwin, config.probe_grid, (config.size, config.size))
                    pj = metrics.ridge_probe(
                        xj[:n_train],
                        torch.from_numpy(jy[:n_train]),
                        xj[n_train:],
                        torch.from_numpy(jy[n_train:]),
                    )
                    row.update(
                        joint_probe_error=pj["error"],
                        joint_probe_chance=pj["chance_error"],
                        joint_probe_r2=pj["r2"],
                    )
                maps[name] = row
            result["encoders"][source.name]["tasks"][task] = {"maps": maps}
        if task == config.tasks[0]:
            figure = {"task": task, "frame": ref_frame}
    for entry in result["encoders"].values():
        finish_encoder(entry)
    result["_figure"] = figure
    return result


def _series(row: dict, prefix: str, values, unit: str):
    return [row.get(f"{prefix}@{v:g}{unit}", np.nan) for v in values]


def plot(result: dict, path) -> None:
    import matplotlib  # lazy: heavy dependency (matplotlib), plotting only

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # lazy: heavy dependency (matplotlib), plotting only

    cfg = result["config"]
    task = cfg["tasks"][0]
    gt = result["ground_truth"][task]
    names = list(result["encoders"])
    fig, axes = plt.subplots(1, 5, figsize=(19, 3.6))
    frame = result.get("_figure", {}).get("frame")
    if frame is not None:
        axes[0].imshow(frame)
    axes[0].set_title(
        f"{task} ({gt['camera']}, {cfg['size']} px)\n{gt['px_per_mm']:.3f} px per mm", fontsize=8
    )
    axes[0].axis("off")
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    rows = {
        n: result["encoders"][n]["tasks"][task]["maps"][result["encoders"][n]["primary_map"]] for n in names
    }
    joint_unit = gt.get("joint_unit")
    panels = [
        (axes[1], "translation (mm)", "", cfg["perturb_mm"], "mm"),
        (axes[2], "rotation (deg)", "", cfg["perturb_deg"], "deg"),
    ]
    if joint_unit:
        panels.append(
            (
                axes[3],
                f"joint ({joint_unit})",
                "joint_",
                cfg["perturb_mm"] if joint_unit == "mm" else cfg["perturb_deg"],
                joint_unit,
            )
        )
    else:
        axes[3].axis("off")
    for ax, title, prefix, values, unit in panels:
        for k, n in enumerate(names):
            ax.plot(
                values,
                _series(rows[n], f"{prefix}obj_change", values, unit),
                "-o",
                c=colors[k % 10],
                ms=3,
                label=f"{n} object",
            )
            ax.plot(
                values,
                _series(rows[n], f"{prefix}bg_change", values, unit),
                "--",
                c=colors[k % 10],
                label=f"{n} background",
            )
        # pixel scale: median image motion of each magnitude (mean over axes)
        px = []
        for v in values:
            ms = [
                c["motion_px"]
                for name, c in gt["cases"].items()
                if name.endswith(f":{v:g}{unit}") and name.startswith("joint:") == bool(prefix)
            ]
            px.append(np.mean(ms) if ms else np.nan)
        ax.set_xticks(values, [f"{v:g}\n{p:.2f}px" for v, p in zip(values, px, strict=True)], fontsize=7)
        ax.set_title(f"{title}: relative change (primary map)", fontsize=8)
        ax.set_xscale("log")
        ax.minorticks_off()
    axes[1].legend(fontsize=6)
    ax = axes[4]
    x = np.arange(len(names))
    ax.bar(x - 0.2, [rows[n].get("probe_error_mm", np.nan) for n in names], 0.4, label="probe error (mm)")
    ax.bar(
        x + 0.2, [rows[n].get("probe_chance_mm", np.nan) for n in names], 0.4, label="chance (mm)", alpha=0.5
    )
    ax.set_xticks(x, names, fontsize=7)
    ax.set_title(f"translation probe, held-out (+-{cfg['probe_max_mm']:g} mm)", fontsize=8)
    ax.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
