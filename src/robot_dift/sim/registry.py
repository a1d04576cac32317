"""Simulator backends by name, and `make_env`: a task's backend builds its adapter.

    env = make_env(EnvConfig("peg-insert-side-v3", image_size=128, split="eval"))

Each backend's adapter module is imported only when a task of that backend is built: MetaWorld,
LIBERO and RoboCasa are heavy and the latter two are usually absent, so their imports stay lazy
(an absent one raises `SimulatorUnavailableError` naming the package). The adapters import
`sim.base`; nothing here is imported by them, so there is no cycle. A new simulator is one adapter
module plus one line in `BACKENDS`.
"""

from __future__ import annotations

import importlib

from robot_dift.sim.base import EnvConfig
from robot_dift.sim.suites import backend_of

# backend -> (module, adapter class)
BACKENDS: dict[str, tuple[str, str]] = {
    "metaworld": ("robot_dift.sim.metaworld_env", "MetaWorldEnv"),
    "libero": ("robot_dift.sim.libero_env", "LiberoEnv"),
    "robocasa": ("robot_dift.sim.robocasa_env", "RoboCasaEnv"),
}


def check_available(task: str) -> None:
    """Raise `SimulatorUnavailableError` (naming what to install) unless `task`'s simulator imports here.

    Cheap (imports, no scene is built): evaluation calls it for every task before it starts."""
    module, _ = BACKENDS[backend_of(task)]
    adapter = importlib.import_module(module)
    check = getattr(adapter, "check_available", None)
    if check is not None:
        check()


def make_env(config: EnvConfig):
    """Build the adapter for `config.task` (imports the simulator only when it is needed)."""
    backend = backend_of(config.task)
    if backend not in BACKENDS:
        raise ValueError(f"no simulator adapter for backend {backend!r} (task {config.task!r})")
    module, name = BACKENDS[backend]
    return getattr(importlib.import_module(module), name)(config)
