"""Policies: the Robot-DIFT policy, the diffusion-policy head, and the protocol that drives them."""

from __future__ import annotations

import os


def load_policy(path: str | os.PathLike, **config_overrides):
    """Load a saved policy directory (written by `RobotDiftPolicy.save_pretrained`), in eval mode."""
    # lazy: keeps 'eval/serve --help' free of transformers/diffusers
    from robot_dift.hub import resolve_source
    from robot_dift.policy.policy import RobotDiftPolicy
    from robot_dift.vla.model import VLAPolicy, is_vla_folder

    path = resolve_source(path, "policy")
    if is_vla_folder(path):  # a saved VLA (robot_dift.vla): its own policy kind
        return VLAPolicy.from_pretrained(path, **config_overrides)
    return RobotDiftPolicy.from_pretrained(path, **config_overrides)
