"""Policies: the Robot-DIFT policy, the diffusion-policy head, and the protocol that drives them.

Other kinds of saved policy (the VLA, `robot_dift.vla`) live in higher layers; each names the file that
marks its folders and the loader that opens them (`register_policy_kind`), and `load_policy` opens any
folder of a registered kind without importing the package that defines it until a folder needs it.
"""

from __future__ import annotations

import importlib
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

# marker file -> its loader: a callable, or "module:attribute.path" imported when a folder needs it
POLICY_KINDS: dict[str, Callable[..., Any] | str] = {}


def register_policy_kind(marker: str, loader: Callable[..., Any] | str) -> None:
    """Folders holding `marker` load with `loader(path, **config_overrides)` (a callable, or its
    "module:attribute" path, imported on first use)."""
    if not marker or "/" in marker:
        raise ValueError(f"marker={marker!r} must be a file name inside the policy folder")
    known = POLICY_KINDS.get(marker)
    if known is not None and known != loader:
        raise ValueError(f"policy kind {marker!r} is already registered (loader {known!r})")
    POLICY_KINDS[marker] = loader


def _resolve(loader: Callable[..., Any] | str) -> Callable[..., Any]:
    if callable(loader):
        return loader
    module, _, attribute = loader.partition(":")
    obj: Any = importlib.import_module(module)
    for part in attribute.split("."):
        obj = getattr(obj, part)
    return obj


def load_policy(path: str | os.PathLike, **config_overrides):
    """Load a saved policy directory (written by `RobotDiftPolicy.save_pretrained`, or a folder of a
    registered kind such as a saved VLA), in eval mode."""
    # lazy: keeps 'eval/serve --help' free of transformers/diffusers
    from robot_dift.hub import resolve_source
    from robot_dift.policy.policy import RobotDiftPolicy

    path = resolve_source(path, "policy")
    for marker, loader in POLICY_KINDS.items():
        if (Path(path) / marker).is_file():
            return _resolve(loader)(path, **config_overrides)
    return RobotDiftPolicy.from_pretrained(path, **config_overrides)
