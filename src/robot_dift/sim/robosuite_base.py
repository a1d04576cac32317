"""What the robosuite-based adapters (LIBERO, RoboCasa) share: observations, reset options, steps.

Both wrap a robosuite environment whose observations are a dict of `<camera>_image` arrays
and robot proprioception. Orientation: robosuite returns MuJoCo's OpenGL rows, bottom row first,
so a raw frame is upside down but not mirrored; reversing the rows (`img[::-1]`) makes it upright
(the LIBERO tests check this against the pinhole projection of scene geoms: a 180-degree rotation,
openpi's convention for LIBERO, leaves the image mirrored left-right). `state` is `_state(raw)`:
by default end-effector position (3) + quaternion (4) + gripper joint positions (2).

A subclass builds `self._env` and implements `_reset_env(episode) -> (raw observation, layout
seed or None)` and `_success()`. `set_render(False)` switches the camera observables off, so
steps whose frames no policy reads skip rendering (`images` is then empty), as MetaWorld does.
"""

from __future__ import annotations

import string
from typing import Any

import gymnasium as gym
import numpy as np

from robot_dift.sim.base import EnvConfig

STATE_DIM = 9
_INSTRUCTION_CHARSET = string.ascii_letters + string.digits + " ,.;:'\"-_()/&!?"


class RobosuiteEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}
    simulator = "robosuite"
    clip_actions = True  # clip to [-1, 1] before stepping (the controller's normalised range)
    terminate_on_success = False  # report success as gymnasium's `terminated`
    state_dim = STATE_DIM
    timing_reference = "robot0_eef_pos"  # an observable that is never switched off

    def _setup(self, config: EnvConfig, env: Any, action_low, action_high, instruction: str = "") -> None:
        """Called by the subclass's __init__ once `env` (the robosuite environment) exists."""
        self.config, self.task, self._env = config, config.task, env
        self.camera_names = tuple(config.cameras)
        self.image_size = config.image_size
        self.action_dim = int(np.asarray(action_low).size)
        self.instruction = instruction
        s = self.image_size
        self.observation_space = gym.spaces.Dict(
            {
                "images": gym.spaces.Dict(
                    {cam: gym.spaces.Box(0, 255, (s, s, 3), np.uint8) for cam in self.camera_names}
                ),
                "state": gym.spaces.Box(-np.inf, np.inf, (self.state_dim,), np.float32),
                # gymnasium's default Text charset is alphanumeric only: instructions have spaces
                "instruction": gym.spaces.Text(max_length=512, charset=_INSTRUCTION_CHARSET),
            }
        )
        self.action_space = gym.spaces.Box(
            np.asarray(action_low, np.float32), np.asarray(action_high, np.float32)
        )
        self._raw: dict | None = None
        self._steps = 0
        self._next_episode = 0
        self._render_on = True

    # -- subclass hooks ----------------------------------------------------------------------------
    def _reset_env(self, episode: int) -> tuple[dict, int | None]:
        raise NotImplementedError

    def _success(self) -> bool:
        raise NotImplementedError

    # -- gymnasium API ------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        options = dict(options or {})
        episode = options.pop("episode", None)
        if options or seed is not None:
            raise ValueError(f"{type(self).__name__}.reset takes only options={{'episode': i}}")
        episode = self._next_episode if episode is None else int(episode)
        self._next_episode = episode + 1
        self._raw, seed_used = self._reset_env(episode)
        self._steps = 0
        return self._observation(), {"success": False, "episode": episode, "layout_seed": seed_used}

    def step(self, action: np.ndarray):
        if self._raw is None:
            raise RuntimeError("call reset() before step()")
        action = np.asarray(action, dtype=np.float32).reshape(-1)
        if action.shape != (self.action_dim,) or not np.all(np.isfinite(action)):
            raise ValueError(f"{self.simulator} actions are finite ({self.action_dim},) arrays, got {action}")
        if self.clip_actions:
            action = np.clip(action, -1.0, 1.0)
        raw, reward, _, _ = self._env.step(action)
        self._raw = raw
        self._steps += 1
        success = bool(self._success())
        truncated = self._steps >= self.config.max_steps
        return (
            self._observation(),
            float(reward),
            success and self.terminate_on_success,
            truncated,
            {"success": success},
        )

    def expert_action(self) -> np.ndarray:
        raise NotImplementedError(
            f"{self.simulator} ships no scripted experts; use its recorded demonstrations"
        )

    def render(self) -> np.ndarray:
        return self._observation()["images"][self.camera_names[0]]

    def close(self) -> None:
        self._env.close()

    def set_render(self, on: bool) -> None:
        """Whether the next steps render the cameras (evaluation skips frames no plan reads)."""
        on = bool(on)
        if on == self._render_on:
            return
        observables = self._env_observables()
        # robosuite samples every observable on a timer (once per control step, at a sub-step the
        # timer picks); a camera switched back on takes the timer state of an observable that was
        # never off, so its frames are the ones it would have given had it rendered all along.
        reference = observables[self.timing_reference]
        for cam in self.camera_names:
            camera = observables[f"{cam}_image"]
            camera.set_enabled(on)
            if on:
                camera._time_since_last_sample = reference._time_since_last_sample
                camera._sampled = reference._sampled
                camera._current_delay = reference._current_delay
        self._render_on = on

    def _env_observables(self) -> dict:
        inner = getattr(self._env, "env", self._env)  # LIBERO's ControlEnv wraps the robosuite env
        return inner._observables

    def _state(self, raw: dict) -> np.ndarray:
        return np.concatenate([raw["robot0_eef_pos"], raw["robot0_eef_quat"], raw["robot0_gripper_qpos"]])

    def _observation(self) -> dict[str, Any]:
        raw = self._raw
        images = {}
        if all(f"{cam}_image" in raw for cam in self.camera_names):
            images = {cam: upright(raw[f"{cam}_image"]) for cam in self.camera_names}
        state = self._state(raw)
        return {"images": images, "state": state.astype(np.float32), "instruction": self.instruction}


def upright(raw_frame: np.ndarray) -> np.ndarray:
    """A robosuite camera frame (OpenGL rows, bottom first) the right way up: rows reversed."""
    return np.ascontiguousarray(raw_frame[::-1])
