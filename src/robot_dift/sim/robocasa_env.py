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

RoboCasa needs `robosuite` (its robocasa branch), `robocasa`, and ~5 GB of kitchen assets
(`python -m robocasa.scripts.download_kitchen_assets`); without them construction fails with a
message naming the missing piece.
"""

from __future__ import annotations

import os
from typing import Any

import gymnasium as gym
import numpy as np

from robot_dift.sim.base import EnvConfig, SimulatorUnavailableError, require_module
from robot_dift.sim.layouts import layout_seed

_INSTALL = "pip install robosuite robocasa (see robocasa.ai for the matching robosuite branch)"
OBJECT_INSTANCE_SPLIT = {"train": "A", "eval": "B"}


class RoboCasaEnv(gym.Env):
    """One RoboCasa task with the observation contract of `robot_dift.sim.base`."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(self, config: EnvConfig):
        require_module("robosuite", _INSTALL, "RoboCasa")
        robocasa = require_module("robocasa", _INSTALL, "RoboCasa")
        env_utils = require_module("robocasa.utils.env_utils", _INSTALL, "RoboCasa")
        assets = os.path.join(os.path.dirname(robocasa.__file__), "models", "assets", "objects")
        if not os.path.isdir(assets):
            raise SimulatorUnavailableError(
                f"RoboCasa's kitchen assets are missing ({assets!r} does not exist). Download them "
                f"(~5 GB) with: python -m robocasa.scripts.download_kitchen_assets"
            )
        self.config = config
        self.task = config.task
        self._env_name = config.task.split("/", 1)[1]
        self.camera_names = tuple(config.cameras)
        self.image_size = config.image_size
        first_seed = layout_seed(self.task, config.split, 0, config.seed)
        self._env = env_utils.create_env(
            self._env_name,
            camera_names=list(self.camera_names),
            camera_widths=self.image_size,
            camera_heights=self.image_size,
            seed=first_seed,
            obj_instance_split=OBJECT_INSTANCE_SPLIT[config.split],
        )
        low, high = self._env.action_spec
        self.action_dim = int(np.asarray(low).size)
        self.state_dim = 9
        self.instruction = ""
        s = self.image_size
        self.observation_space = gym.spaces.Dict(
            {
                "images": gym.spaces.Dict(
                    {cam: gym.spaces.Box(0, 255, (s, s, 3), np.uint8) for cam in self.camera_names}
                ),
                "state": gym.spaces.Box(-np.inf, np.inf, (self.state_dim,), np.float32),
                "instruction": gym.spaces.Text(max_length=512),
            }
        )
        self.action_space = gym.spaces.Box(np.asarray(low, np.float32), np.asarray(high, np.float32))
        self._raw: dict | None = None
        self._steps = 0
        self._next_episode = 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        options = dict(options or {})
        episode = options.pop("episode", None)
        if options or seed is not None:
            raise ValueError("RoboCasaEnv.reset takes only options={'episode': i}")
        episode = self._next_episode if episode is None else int(episode)
        self._next_episode = episode + 1
        seed_used = layout_seed(self.task, self.config.split, episode, self.config.seed)
        self._env.rng = np.random.default_rng(seed_used)
        self._raw = self._env.reset()
        self._steps = 0
        self.instruction = str(self._env.get_ep_meta().get("lang", ""))
        return self._observation(), {"success": False, "episode": episode, "layout_seed": seed_used}

    def step(self, action: np.ndarray):
        if self._raw is None:
            raise RuntimeError("call reset() before step()")
        action = np.asarray(action, dtype=np.float32).reshape(-1)
        if action.shape != (self.action_dim,) or not np.all(np.isfinite(action)):
            raise ValueError(f"RoboCasa actions are finite ({self.action_dim},) arrays, got {action}")
        raw, reward, _, _ = self._env.step(action)
        self._raw = raw
        self._steps += 1
        success = bool(self._env._check_success())
        truncated = self._steps >= self.config.max_steps
        return self._observation(), float(reward), False, truncated, {"success": success}

    def expert_action(self) -> np.ndarray:
        raise NotImplementedError("RoboCasa ships no scripted experts; use its recorded demonstrations")

    def sim_state(self) -> np.ndarray:
        return np.asarray(self._env.sim.get_state().flatten(), dtype=np.float64)

    def render(self) -> np.ndarray:
        return self._observation()["images"][self.camera_names[0]]

    def close(self) -> None:
        self._env.close()

    def _observation(self) -> dict[str, Any]:
        raw = self._raw
        images = {cam: np.ascontiguousarray(raw[f"{cam}_image"][::-1]) for cam in self.camera_names}
        state = np.concatenate([raw["robot0_eef_pos"], raw["robot0_eef_quat"], raw["robot0_gripper_qpos"]])
        return {"images": images, "state": state.astype(np.float32), "instruction": self.instruction}


__all__ = ["RoboCasaEnv", "SimulatorUnavailableError"]
