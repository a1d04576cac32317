"""What every simulator adapter shares: its config and its observation contract (`make_env` lives in
`robot_dift.sim.registry`).

Every adapter (MetaWorld, LIBERO, RoboCasa) is a `gymnasium.Env` whose observations are

    {"images": {camera: (h, w, 3) uint8, upright}, "state": (Ds,) float32, "instruction": str}

plus, where the simulator exposes its objects' poses (MetaWorld), `"object_state": (Do,) float32`
(what the `oracle-state` reference arm reads in place of images), and whose `info` carries
`success` (bool). Adapters also expose `task`, `instruction`,
`camera_names`, `image_size`, `action_dim`, `sim_state()` (flattened qpos + qvel, float64) and,
where the simulator ships one, `expert_action()` (scripted expert; MetaWorld only).
Layouts come from `robot_dift.sim.layouts`: `reset(options={"episode": i})` builds episode i of
the configured split, so training and evaluation scenes never overlap.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass

from robot_dift.errors import UserFacingError
from robot_dift.sim.layouts import Split, check_split
from robot_dift.sim.suites import backend_of, check_task

# backend -> (third-person camera, wrist camera), the paper's two views
DEFAULT_CAMERAS: dict[str, tuple[str, ...]] = {
    "metaworld": ("corner", "gripperPOV"),
    "libero": ("agentview", "robot0_eye_in_hand"),
    "robocasa": ("robot0_agentview_left", "robot0_eye_in_hand"),
}


class SimulatorUnavailableError(UserFacingError, RuntimeError):
    """A simulator's package or assets are missing on this machine (the message says which)."""


@dataclass(frozen=True)
class EnvConfig:
    """One environment: a task, its cameras and resolution, and which layouts it draws.

    task:        task name (see `robot_dift.sim.suites`)
    cameras:     camera names in the order policies see them; None takes the backend's
                 third-person + wrist pair (`DEFAULT_CAMERAS`)
    image_size:  square render side in pixels (the paper uses 256; 128 keeps CPU runs fast)
    split:       "train" layouts for demonstrations, "eval" layouts for closed-loop evaluation
    seed:        base seed hashed into every layout seed
    max_steps:   episode length cap (truncation)
    render_images: False skips rendering (state-only use, e.g. checking experts)
    """

    task: str
    cameras: tuple[str, ...] | None = None
    image_size: int = 128
    split: Split = "train"
    seed: int = 0
    max_steps: int = 500
    render_images: bool = True

    def __post_init__(self) -> None:
        check_task(self.task)
        check_split(self.split)
        if self.cameras is None:
            object.__setattr__(self, "cameras", DEFAULT_CAMERAS[backend_of(self.task)])
        if isinstance(self.cameras, str):
            raise ValueError(f"cameras must be a tuple of names, got the string {self.cameras!r}")
        object.__setattr__(self, "cameras", tuple(self.cameras))
        if not 8 <= self.image_size <= 2048:
            raise ValueError(f"image_size must be in [8, 2048] pixels, got {self.image_size=}")
        if self.max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {self.max_steps=}")
        if self.seed < 0:
            raise ValueError(f"seed must be >= 0, got {self.seed=}")


def require_module(module: str, install_hint: str, simulator: str):
    """Import `module` or raise SimulatorUnavailableError naming the package and how to get it."""

    try:
        return importlib.import_module(module)
    except ImportError as err:
        raise SimulatorUnavailableError(
            f"{simulator} needs the Python package {module!r}, which is not importable here ({err}). "
            f"Install it with: {install_hint}"
        ) from err
