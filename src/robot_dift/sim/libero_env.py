"""LIBERO tasks behind the same interface as `MetaWorldEnv` (for users who have LIBERO's assets).

Task names are `<libero suite>/<task name>`, e.g. `libero_10/KITCHEN_SCENE3_turn_on_the_stove_and_
put_the_moka_pot_on_it` (the suite `libero-10` lists all ten). Layouts follow LIBERO's protocol:
evaluation episode i starts from the benchmark's fixed initial state i (50 per task, disjoint
from the states its demonstrations were recorded in); training episodes reset LIBERO's own
placement sampler from `layout_seed(task, "train", i, seed)`. After each reset the arm holds
still for `SETTLE_STEPS` steps so that objects come to rest, as LIBERO's evaluation scripts do.

Observations: `images` from the named robosuite cameras (default `agentview` and
`robot0_eye_in_hand`), flipped to upright (robosuite returns OpenGL bottom-up rows); `state` =
end-effector position (3) + quaternion (4) + gripper joint positions (2); actions are LIBERO's
7-d delta end-effector pose + gripper in [-1, 1]. LIBERO ships no scripted experts.

LIBERO needs `pip install libero` *and* its scene/object assets, which it downloads on first use
(`libero.libero.get_libero_path("assets")`); without them construction fails with a message
naming the missing piece.
"""

from __future__ import annotations

import difflib
import os
from typing import Any

import gymnasium as gym
import numpy as np

from robot_dift.sim.base import EnvConfig, SimulatorUnavailableError, require_module
from robot_dift.sim.layouts import layout_seed

SETTLE_STEPS = 10
_NOOP = np.array([0, 0, 0, 0, 0, 0, -1], dtype=np.float32)
_INSTALL = "pip install libero  (then run once with network access so it fetches its assets)"


def _libero_modules():
    require_module("libero", _INSTALL, "LIBERO")
    benchmark = require_module("libero.libero.benchmark", _INSTALL, "LIBERO")
    libero_root = require_module("libero.libero", _INSTALL, "LIBERO")
    envs = require_module("libero.libero.envs", _INSTALL, "LIBERO")
    return benchmark, libero_root.get_libero_path, envs.OffScreenRenderEnv


class LiberoEnv(gym.Env):
    """One LIBERO task with the observation contract of `robot_dift.sim.base`."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(self, config: EnvConfig):
        benchmark, get_libero_path, OffScreenRenderEnv = _libero_modules()
        self.config = config
        self.task = config.task
        suite_name, task_name = config.task.split("/", 1)
        suites = benchmark.get_benchmark_dict()
        if suite_name not in suites:
            raise ValueError(f"unknown LIBERO suite {suite_name!r}; installed suites: {sorted(suites)}")
        suite = suites[suite_name]()
        names = list(suite.get_task_names())
        if task_name not in names:
            close = difflib.get_close_matches(task_name, names, n=2)
            raise ValueError(
                f"LIBERO suite {suite_name!r} has no task {task_name!r}; close: {close}; all: {names}"
            )
        self._task_id = names.index(task_name)
        task = suite.get_task(self._task_id)
        self.instruction = str(task.language)
        bddl = os.path.join(get_libero_path("bddl_files"), task.problem_folder, task.bddl_file)
        assets = get_libero_path("assets")
        for what, path in (("task file (bddl)", bddl), ("asset folder", assets)):
            if not os.path.exists(path):
                raise SimulatorUnavailableError(
                    f"LIBERO's {what} {path!r} does not exist: the libero package is installed but its "
                    f"assets are not. Fetch them with network access (LIBERO downloads them on first use) "
                    f"or point ~/.libero/config.yaml at a copy."
                )
        self._init_states = suite.get_task_init_states(self._task_id) if config.split == "eval" else None
        self.camera_names = tuple(config.cameras)
        self.image_size = config.image_size
        self._env = OffScreenRenderEnv(
            bddl_file_name=bddl,
            camera_names=list(self.camera_names),
            camera_heights=self.image_size,
            camera_widths=self.image_size,
        )
        self.action_dim = 7
        self.state_dim = 9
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
        self.action_space = gym.spaces.Box(-1.0, 1.0, (self.action_dim,), np.float32)
        self._raw: dict | None = None
        self._steps = 0
        self._next_episode = 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        options = dict(options or {})
        episode = options.pop("episode", None)
        if options or seed is not None:
            raise ValueError("LiberoEnv.reset takes only options={'episode': i}")
        episode = self._next_episode if episode is None else int(episode)
        self._next_episode = episode + 1
        if self._init_states is not None:
            if episode >= len(self._init_states):
                raise ValueError(
                    f"LIBERO provides {len(self._init_states)} evaluation initial states for {self.task!r}; "
                    f"episode {episode} does not exist"
                )
            self._env.reset()
            raw = self._env.set_init_state(self._init_states[episode])
            seed_used = None
        else:
            seed_used = layout_seed(self.task, "train", episode, self.config.seed)
            self._env.seed(seed_used)
            raw = self._env.reset()
        for _ in range(SETTLE_STEPS):
            raw, _, _, _ = self._env.step(_NOOP)
        self._raw, self._steps = raw, 0
        return self._observation(), {"success": False, "episode": episode, "layout_seed": seed_used}

    def step(self, action: np.ndarray):
        if self._raw is None:
            raise RuntimeError("call reset() before step()")
        action = np.asarray(action, dtype=np.float32).reshape(-1)
        if action.shape != (self.action_dim,) or not np.all(np.isfinite(action)):
            raise ValueError(f"LIBERO actions are finite ({self.action_dim},) arrays, got {action}")
        raw, reward, _, _ = self._env.step(np.clip(action, -1.0, 1.0))
        self._raw = raw
        self._steps += 1
        success = bool(self._env.check_success())
        truncated = self._steps >= self.config.max_steps
        return self._observation(), float(reward), success, truncated, {"success": success}

    def expert_action(self) -> np.ndarray:
        raise NotImplementedError("LIBERO ships no scripted experts; use its recorded demonstrations")

    def sim_state(self) -> np.ndarray:
        return np.asarray(self._env.get_sim_state(), dtype=np.float64)

    def render(self) -> np.ndarray:
        return self._observation()["images"][self.camera_names[0]]

    def close(self) -> None:
        self._env.close()

    def _observation(self) -> dict[str, Any]:
        raw = self._raw
        images = {cam: np.ascontiguousarray(raw[f"{cam}_image"][::-1]) for cam in self.camera_names}
        state = np.concatenate([raw["robot0_eef_pos"], raw["robot0_eef_quat"], raw["robot0_gripper_qpos"]])
        return {"images": images, "state": state.astype(np.float32), "instruction": self.instruction}


__all__ = ["LiberoEnv", "SimulatorUnavailableError"]
