"""RoboCasa kitchen tasks behind the same interface as `MetaWorldEnv` (for users with its assets).

Task names are `robocasa/<EnvName>` (the suite `robocasa-24` lists the paper's 24). The env is
built with `robocasa.utils.env_utils.create_env` (PandaOmron, offscreen rendering). Train and
evaluation scenes are disjoint as in RoboCasa's protocol: training episodes use object instance
split "A", evaluation episodes split "B" (`obj_instance_split`), and every episode draws its
kitchen layout, style and placements from `layout_seed(task, split, i, seed)`, set as the env's
`rng` before a hard reset (robosuite rebuilds the model and its placement samplers from `rng`).

Observations: `images` from the named cameras (default `robot0_agentview_left` and
`robot0_eye_in_hand`), flipped to upright (robosuite returns OpenGL bottom-up rows); `state` =
end-effector position (3) + quaternion (4) + gripper joint positions (2); actions are the
robot's composite-controller actions (`env.action_spec`). Success is `env._check_success()`.

RoboCasa needs `robosuite` (its robocasa branch), `robocasa`, and about 10 GB of kitchen assets
(`python -m robocasa.scripts.download_kitchen_assets`); without them construction fails with a
message naming the missing piece.
"""

from __future__ import annotations

import os

import numpy as np

from robot_dift.sim.base import EnvConfig, SimulatorUnavailableError, require_module
from robot_dift.sim.layouts import layout_seed
from robot_dift.sim.robosuite_base import RobosuiteEnv

_INSTALL = (
    "pip install robosuite robocasa (see robocasa.ai for the matching robosuite branch; robocasa pins "
    "mujoco 3.3.1, metaworld 3.3.0, so use a separate venv: docs/benchmarks.md)"
)
OBJECT_INSTANCE_SPLIT = {"train": "A", "eval": "B"}


def check_available() -> None:
    """robosuite's and RoboCasa's packages import (the kitchen assets are checked when a task is built)."""
    require_module("robosuite", _INSTALL, "RoboCasa")
    require_module("robocasa", _INSTALL, "RoboCasa")


class RoboCasaEnv(RobosuiteEnv):
    """One RoboCasa task with the observation contract of `robot_dift.sim.base`."""

    simulator = "RoboCasa"
    clip_actions = False  # the composite controller's own action_spec bounds

    def __init__(self, config: EnvConfig):
        require_module("robosuite", _INSTALL, "RoboCasa")
        robocasa = require_module("robocasa", _INSTALL, "RoboCasa")
        env_utils = require_module("robocasa.utils.env_utils", _INSTALL, "RoboCasa")
        assets = os.path.join(os.path.dirname(robocasa.__file__), "models", "assets", "objects")
        if not os.path.isdir(assets):
            raise SimulatorUnavailableError(
                f"RoboCasa's kitchen assets are missing ({assets!r} does not exist). Download them "
                f"(about 10 GB, from Box) with: python -m robocasa.scripts.download_kitchen_assets"
            )
        self._env_name = config.task.split("/", 1)[1]
        env = env_utils.create_env(
            self._env_name,
            camera_names=list(config.cameras),
            camera_widths=config.image_size,
            camera_heights=config.image_size,
            seed=layout_seed(config.task, config.split, 0, config.seed),
            obj_instance_split=OBJECT_INSTANCE_SPLIT[config.split],
        )
        low, high = env.action_spec
        self._setup(config, env, low, high)

    def _reset_env(self, episode: int) -> tuple[dict, int | None]:
        seed_used = layout_seed(self.task, self.config.split, episode, self.config.seed)
        self._env.rng = np.random.default_rng(seed_used)
        raw = self._env.reset()
        self.instruction = str(self._env.get_ep_meta().get("lang", ""))
        return raw, seed_used

    def _success(self) -> bool:
        return self._env._check_success()

    def sim_state(self) -> np.ndarray:
        return np.asarray(self._env.sim.get_state().flatten(), dtype=np.float64)


__all__ = ["RoboCasaEnv", "SimulatorUnavailableError"]
