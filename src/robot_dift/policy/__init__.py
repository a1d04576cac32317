"""Policies: the Robot-DIFT policy, the diffusion-policy head, and the protocol that drives them."""

from __future__ import annotations

import os


def load_policy(path: str | os.PathLike, **config_overrides):
    """Load a saved policy directory (written by `RobotDiftPolicy.save_pretrained`), in eval mode."""
    # lazy: keeps 'eval/serve --help' free of transformers/diffusers
    from robot_dift.policy.policy import RobotDiftPolicy

    return RobotDiftPolicy.from_pretrained(path, **config_overrides)
