"""The grid's VLA arms (`training = "vla"`): the job that fine-tunes a VLA and how the plan builds it.

    [[arms]]
    name = "vla-dinosiglip"          # OpenVLA's design at CPU scale: DINO stand-in + SigLIP, fused
    encoder = "dinov2"
    maps = ["L10"]                   # the tower part's map (OpenVLA: the second-to-last block)
    tower = ["siglip:L0"]            # further registry parts "encoder[@source][:map]", by channel
    training = "vla"

    [[arms]]
    name = "dift-vla"                # Robot-DIFT after Stage I (shared with the DP arm), frozen
    encoder = "robot-dift"
    stage1 = "anneal"                # the tower part is the export's S2-FPN map ("s2fpn")
    training = "vla"

The job (`kind = "vla"`) trains `robot_dift.vla` on the target demonstrations with the spec's
`[budgets]` vla_* fields and exports <out>/policy, which the arm's evaluation cells load like any
other policy (one action per forward pass).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

VLA_KIND = "vla"
_EST_VLA_STEP_S = 0.5  # tiny VLA step at batch 16, frozen tower recomputed (this CPU, loaded)


def tower_specs(arm, source: str | None) -> list[str]:
    """The arm's tower as `robot_dift.vla.presets` specs: its encoder (+ source, map), then `arm.tower`."""
    head = arm.encoder + (f"@{source}" if source else "")
    if arm.maps:
        head += f":{arm.maps[0]}"
    return [head, *arm.tower]


def vla_job_params(plan, arm, seed: int, source: str | None) -> dict[str, Any]:
    spec = plan.spec
    b, d = spec.budgets, spec.data
    return {
        "preset": spec.preset,
        "data": [str(plan.demos["target"])],
        "towers": tower_specs(arm, source),
        "camera": d.cameras[0],
        "image_size": d.image_size,
        "mode": b.vla_mode,
        "overrides": {
            "run.steps": b.vla_steps,
            "optim.batch_size": b.vla_batch,
            "optim.lr": b.vla_lr,
            "run.seed": seed,
            "run.num_threads": 1,
            "run.log_every": 10,
            "run.save_every": 100,
            "run.tracker": "none",
        },
    }


def vla_estimate_s(plan) -> float:
    return plan.spec.budgets.vla_steps * _EST_VLA_STEP_S + 60.0


def run_vla(params: dict[str, Any], out: Path) -> None:
    """The grid job: resolve the VLA from the params, train (resuming), export <out>/policy."""
    # lazy: one process per job, which loads only its own kind's stack
    from robot_dift.config import apply_overrides
    from robot_dift.data import open_dataset
    from robot_dift.train.config import DataConfig
    from robot_dift.train.runner import RunConfig, checkpoint_dirs
    from robot_dift.vla.presets import resolve_vla
    from robot_dift.vla.train import VLATrainConfig, train_vla

    reader = open_dataset(params["data"][0])
    vla = resolve_vla(
        params["preset"],
        params["towers"],
        action_dim=reader.action_dim,
        camera=params["camera"],
        image_size=params["image_size"],
        mode=params["mode"],
    )
    cfg = VLATrainConfig(vla=vla, data=DataConfig(paths=tuple(params["data"])), run=RunConfig(out=str(out)))
    cfg = apply_overrides(cfg, params["overrides"])
    summary = train_vla(cfg, resume=bool(checkpoint_dirs(out)), progress=False)
    print(json.dumps(summary), flush=True)
