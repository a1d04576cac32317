"""Kind `caption` (paper Fig. S6d): how much do features and actions depend on the instruction?

For every task x layout frame, the correct instruction is replaced by the empty one ("") and by a
wrong one (another task's: `wrong_task`, default the next task alphabetically). Per map:

    rel_change_empty / rel_change_wrong   ||f(correct) - f(other)|| / ||f(correct)|| per frame, mean
    cka_empty / cka_wrong                 linear CKA between f(correct) and f(other) (all frames'
                                          locations as examples): 1 = the same representation

and for a source that predicts actions, at the encoder's top level:

    action_rel_change_empty / _wrong      the same ratio for the (H, Da) predicted trajectory,
                                          with the head's initial noise seeded identically

A text-blind source (pixels, random) scores exactly 0 / 1 here, which is the correct reading.
"""

from __future__ import annotations

import numpy as np
import torch

from robot_dift.diagnose import metrics
from robot_dift.diagnose.config import DiagnoseConfig, finish_encoder, log, new_result
from robot_dift.diagnose.features import FeatureSource
from robot_dift.diagnose.groundtruth import Scene
from robot_dift.sim.instructions import METAWORLD_INSTRUCTIONS

KIND = "caption"
HEADLINE = ("rel_change_empty", "rel_change_wrong", "cka_empty", "cka_wrong", "action_rel_change_wrong")
VARIANTS = ("empty", "wrong")


def wrong_task_of(task: str, config: DiagnoseConfig) -> str:
    if config.wrong_task is not None:
        if config.wrong_task not in METAWORLD_INSTRUCTIONS or config.wrong_task == task:
            raise ValueError(f"wrong_task {config.wrong_task!r} must be a MetaWorld task other than {task!r}")
        return config.wrong_task
    names = sorted(METAWORLD_INSTRUCTIONS)
    return names[(names.index(task) + 1) % len(names)]


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    """Mean over the leading axis of ||a_i - b_i|| / ||a_i||."""
    a, b = a.flatten(1).float(), b.flatten(1).float()
    return float(((a - b).norm(dim=1) / a.norm(dim=1).clamp_min(1e-12)).mean())


def run(sources: list[FeatureSource], config: DiagnoseConfig) -> dict:
    result = new_result(KIND, config, sources)
    for task in config.tasks:
        wrong = wrong_task_of(task, config)
        captions = {
            "correct": METAWORLD_INSTRUCTIONS[task],
            "empty": "",
            "wrong": METAWORLD_INSTRUCTIONS[wrong],
        }
        cams = list(dict.fromkeys([config.camera, *(c for s in sources for c in s.action_cameras)]))
        views: dict[str, list[np.ndarray]] = {c: [] for c in cams}
        states, records = [], []
        for ep in config.episodes:
            with Scene(task, config.size, ep, config.split, config.layout_seed) as scene:
                for c in cams:
                    views[c].append(scene.render(c))
                states.append(scene.proprio())
                records.append(scene.describe())
        views_np = {c: np.stack(v) for c, v in views.items()}
        images, n = views_np[config.camera], len(config.episodes)
        result["ground_truth"][task] = {"captions": captions, "wrong_task": wrong, "frames": records}
        for source in sources:
            log(KIND, f"{task}: {source.name} ({n} frames x 3 captions)")
            feats = {k: source(images, [c] * n) for k, c in captions.items()}
            maps = {}
            for name in feats["correct"]:
                ref = feats["correct"][name]
                row = {}
                for v in VARIANTS:
                    other = feats[v][name]
                    row[f"rel_change_{v}"] = _rel(ref, other)
                    row[f"cka_{v}"] = metrics.linear_cka(metrics.tokens(ref), metrics.tokens(other))
                maps[name] = row
            entry = {"maps": maps}
            if source.action_cameras:
                acts = {
                    k: source.actions(
                        {c: views_np[c] for c in source.action_cameras},
                        [c] * n,
                        np.stack(states),
                        config.seed,
                    )
                    for k, c in captions.items()
                }
                for v in VARIANTS:
                    entry[f"action_rel_change_{v}"] = _rel(acts["correct"], acts[v])
            result["encoders"][source.name]["tasks"][task] = entry
    for source in sources:
        entry = result["encoders"][source.name]
        if source.action_cameras:
            for v in VARIANTS:
                key = f"action_rel_change_{v}"
                entry[key] = float(np.mean([t[key] for t in entry["tasks"].values()]))
        else:
            entry["notes"].append(f"{source.name} predicts no actions: action_rel_change skipped")
        finish_encoder(entry)
    return result


def plot(result: dict, path) -> None:
    import matplotlib  # lazy: heavy dependency (matplotlib), plotting only

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # lazy: heavy dependency (matplotlib), plotting only

    names = list(result["encoders"])
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.4))
    x = np.arange(len(names))
    for k, v in enumerate(VARIANTS):
        axes[0].bar(
            x + 0.4 * k, [result["encoders"][n].get(f"rel_change_{v}", np.nan) for n in names], 0.4, label=v
        )
        axes[1].bar(x + 0.4 * k, [result["encoders"][n].get(f"cka_{v}", np.nan) for n in names], 0.4, label=v)
        axes[2].bar(
            x + 0.4 * k,
            [result["encoders"][n].get(f"action_rel_change_{v}", np.nan) for n in names],
            0.4,
            label=v,
        )
    titles = (
        "relative feature change (primary map)",
        "CKA correct vs other (primary)",
        "relative action change",
    )
    for ax, title in zip(axes, titles, strict=True):
        ax.set_xticks(x + 0.2, names, fontsize=7)
        ax.set_title(title, fontsize=8)
        ax.legend(fontsize=7)
    for i, n in enumerate(names):
        if not result["sources"][n]["actions"]:
            axes[2].text(i + 0.2, 0.0, "no actions", rotation=90, fontsize=6, ha="center", va="bottom")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
