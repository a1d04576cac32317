"""Small builders shared by the tests (tiny preset, the same resolution path the commands use)."""

from __future__ import annotations

from typing import Any

import torch

from robot_dift.constants import OBS_IMAGES, TASK


def tiny_policy_config(
    encoder: str = "robot-dift", readout: str = "s2fpn", encoder_fields=None, **fields: Any
):
    from robot_dift.presets import resolve_encoder, resolve_policy

    source = fields.pop("encoder_source", None)
    enc = resolve_encoder("tiny", encoder, source, **(encoder_fields or {}))
    return resolve_policy("tiny", enc, readout, **fields)


def tiny_policy(encoder: str = "robot-dift", readout: str = "s2fpn", encoder_fields=None, **fields: Any):
    from robot_dift.policy.policy import RobotDiftPolicy

    return RobotDiftPolicy(tiny_policy_config(encoder, readout, encoder_fields, **fields))


def tiny_obs(b: int = 2, views: int = 2, to: int = 2, size: int = 64, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    return {
        OBS_IMAGES: torch.randint(0, 256, (b, to, views, 3, size, size), dtype=torch.uint8, generator=g),
        TASK: ["press the button", "insert the peg", "open the drawer", "close the drawer"][:b],
    }
