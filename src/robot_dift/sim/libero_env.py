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

import numpy as np

from robot_dift.sim.base import EnvConfig, SimulatorUnavailableError, require_module
from robot_dift.sim.layouts import layout_seed
from robot_dift.sim.robosuite_base import RobosuiteEnv

SETTLE_STEPS = 10
_NOOP = np.array([0, 0, 0, 0, 0, 0, -1], dtype=np.float32)
_INSTALL = "pip install libero  (then run once with network access so it fetches its assets)"


def check_available() -> None:
    """LIBERO's package imports (its assets are checked when a task is built)."""
    _libero_modules()


def _libero_modules():
    require_module("libero", _INSTALL, "LIBERO")
    benchmark = require_module("libero.libero.benchmark", _INSTALL, "LIBERO")
    libero_root = require_module("libero.libero", _INSTALL, "LIBERO")
    envs = require_module("libero.libero.envs", _INSTALL, "LIBERO")
    return benchmark, libero_root.get_libero_path, envs.OffScreenRenderEnv


class LiberoEnv(RobosuiteEnv):
    """One LIBERO task with the observation contract of `robot_dift.sim.base`."""

    simulator = "LIBERO"
    terminate_on_success = True  # LIBERO's episodes end at success

    def __init__(self, config: EnvConfig):
        benchmark, get_libero_path, OffScreenRenderEnv = _libero_modules()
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
        env = OffScreenRenderEnv(
            bddl_file_name=bddl,
            camera_names=list(config.cameras),
            camera_heights=config.image_size,
            camera_widths=config.image_size,
        )
        self._setup(config, env, -np.ones(7), np.ones(7), str(task.language))

    def _reset_env(self, episode: int) -> tuple[dict, int | None]:
        if self._init_states is not None:
            if episode >= len(self._init_states):
                raise ValueError(
                    f"LIBERO provides {len(self._init_states)} evaluation initial states for {self.task!r}; "
                    f"episode {episode} does not exist"
                )
            self._env.reset()
            raw, seed_used = self._env.set_init_state(self._init_states[episode]), None
        else:
            seed_used = layout_seed(self.task, "train", episode, self.config.seed)
            self._env.seed(seed_used)
            raw = self._env.reset()
        for _ in range(SETTLE_STEPS):
            raw, _, _, _ = self._env.step(_NOOP)
        return raw, seed_used

    def _success(self) -> bool:
        return self._env.check_success()

    def sim_state(self) -> np.ndarray:
        return np.asarray(self._env.get_sim_state(), dtype=np.float64)


__all__ = ["LiberoEnv", "SimulatorUnavailableError"]
