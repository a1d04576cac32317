"""MetaWorld v3 tasks as a gymnasium environment with the paper's observations.

    env = MetaWorldEnv(EnvConfig("peg-insert-side-v3", image_size=128, split="eval"))
    obs, info = env.reset(options={"episode": 3})      # episode 3 of the held-out layouts
    obs["images"]["corner"]      # (128, 128, 3) uint8, upright third-person view
    obs["images"]["gripperPOV"]  # (128, 128, 3) uint8, wrist-like view
    obs["state"]                 # (4,) float32: end-effector xyz + gripper opening (obs[:4])
    obs["object_state"]          # (14,) float32: the task's objects' poses as the env knows them (obs[4:18])
    obs["instruction"]           # "pick up the peg and insert it sideways into the hole in the block"
    obs, reward, terminated, truncated, info = env.step(env.expert_action())
    info["success"]              # bool

The underlying MetaWorld env is built goal-observable (the 39-d observation includes the goal),
because the scripted experts in `metaworld.policies` read the goal from it; policies never see
that vector, only images, the 4-d proprio and the instruction (and `object_state`, which only the
`oracle-state` reference arm reads: the simulator's object poses in place of perception). Layouts: MetaWorld draws object
and goal positions from `env.np_random` at reset when `seeded_rand_vec` is on; each episode
seeds it with `layout_seed(task, split, episode, base_seed)` (`robot_dift.sim.layouts`).
MetaWorld never terminates an episode (`terminated` is always False, as upstream); success is
`info["success"]` and truncation comes at `max_steps`.
"""

from __future__ import annotations

import os
import warnings

os.environ.setdefault("MUJOCO_GL", "egl")

from typing import Any  # noqa: E402

import gymnasium as gym  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from robot_dift.sim.base import EnvConfig  # noqa: E402
from robot_dift.sim.instructions import METAWORLD_INSTRUCTIONS  # noqa: E402
from robot_dift.sim.layouts import layout_seed, split_of_seed  # noqa: E402
from robot_dift.sim.render import METAWORLD_CAMERAS, CameraRenderer, check_cameras  # noqa: E402

STATE_DIM = 4  # hand xyz + normalised gripper opening: MetaWorld obs[:4]
# MetaWorld obs[4:18]: up to two objects, each position (3) then quaternion (4), zero-padded (a task with
# one object fills 7 of the 14); obs[18:36] repeats obs[:18] one step earlier (frame stacking), obs[36:39]
# is the goal. The objects are read from MuJoCo's bodies and sites (`_get_pos_objects`,
# `_get_quat_objects`), which covers fixed objects placed through `model.body_pos` (the button box).
OBJECT_STATE = slice(STATE_DIM, 18)
OBJECT_STATE_DIM = 14
ACTION_DIM = 4  # hand delta xyz + gripper effort, each in [-1, 1]
# Character set of gymnasium's Text space for the instruction (all of METAWORLD_INSTRUCTIONS).
_INSTRUCTION_CHARSET = "abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789 ,.-'_"


class MetaWorldEnv(gym.Env):
    """One MetaWorld v3 task with seeded train / eval layouts and fast two-camera rendering."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 80}

    def __init__(self, config: EnvConfig):
        # lazy: heavy dependency (metaworld/mujoco)
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS
        from metaworld.policies import ENV_POLICY_MAP

        self.config = config
        self.task = config.task
        if self.task not in ALL_V3_ENVIRONMENTS:
            raise ValueError(f"the installed metaworld package has no task {self.task!r}")
        self.camera_names = check_cameras(config.cameras, METAWORLD_CAMERAS)
        self.image_size = config.image_size
        self.instruction = METAWORLD_INSTRUCTIONS[self.task]
        self.action_dim = ACTION_DIM
        self.state_dim = STATE_DIM
        self.render_mode = "rgb_array"

        env = ALL_V3_ENVIRONMENTS[self.task](width=self.image_size, height=self.image_size)
        # Goal-observable, seeded layouts (what MetaWorld's MT benchmarks do internally).
        env._partially_observable = False
        del env.sawyer_observation_space  # cached_property: recomputed with the goal included
        env._set_task_called = True
        env._freeze_rand_vec = False
        env.seeded_rand_vec = True
        env.max_path_length = config.max_steps
        self._env = env
        self._expert = ENV_POLICY_MAP[self.task]()
        self._renderer = CameraRenderer(env.model, self.image_size) if config.render_images else None

        s = self.image_size
        self.observation_space = gym.spaces.Dict(
            {
                "images": gym.spaces.Dict(
                    {cam: gym.spaces.Box(0, 255, (s, s, 3), np.uint8) for cam in self.camera_names}
                ),
                # MetaWorld clips its observation to these bounds (hand limits, gripper in [-1, 1])
                "state": gym.spaces.Box(
                    env.sawyer_observation_space.low[:STATE_DIM].astype(np.float32),
                    env.sawyer_observation_space.high[:STATE_DIM].astype(np.float32),
                ),
                "object_state": gym.spaces.Box(
                    env.sawyer_observation_space.low[OBJECT_STATE].astype(np.float32),
                    env.sawyer_observation_space.high[OBJECT_STATE].astype(np.float32),
                ),
                "instruction": gym.spaces.Text(max_length=256, min_length=1, charset=_INSTRUCTION_CHARSET),
            }
        )
        self.action_space = gym.spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32)
        self._full_obs: np.ndarray | None = None
        self._object_state: np.ndarray | None = None
        self._render_next = True
        self._steps = 0
        self._next_episode = 0
        self.episode: int | None = None
        self.layout_seed: int | None = None

    # ---------------------------------------------------------------- gymnasium API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Start an episode.

        options={"episode": i}: episode i of the configured split (the usual way);
        seed=s: the raw layout seed s, which must lie in the configured split's range;
        neither: the episode after the previous one.
        """
        options = dict(options or {})
        episode = options.pop("episode", None)
        if options:
            raise ValueError(f"unknown reset options {sorted(options)}; only 'episode' is accepted")
        if seed is not None and episode is not None:
            raise ValueError(f"give either seed={seed} or options['episode']={episode}, not both")
        if seed is not None:
            if split_of_seed(seed) != self.config.split:
                raise ValueError(
                    f"layout seed {seed} belongs to the {split_of_seed(seed)!r} split, "
                    f"but this env draws {self.config.split!r} layouts"
                )
            self.episode, self.layout_seed = None, int(seed)
        else:
            episode = self._next_episode if episode is None else int(episode)
            self.episode = episode
            self.layout_seed = layout_seed(self.task, self.config.split, episode, self.config.seed)
            self._next_episode = episode + 1
        super().reset(seed=self.layout_seed)  # gymnasium's own np_random, seeded like the layout
        self._env.seed(self.layout_seed)
        full_obs, _ = self._env.reset()
        self._full_obs = full_obs
        self._object_state = self._objects_now()
        self._render_next = True
        self._steps = 0
        info = {
            "success": False,
            "layout_seed": self.layout_seed,
            "episode": self.episode,
            "split": self.config.split,
        }
        return self._observation(), info

    def step(self, action: np.ndarray):
        if self._full_obs is None:
            raise RuntimeError("call reset() before step()")
        if self._steps >= self.config.max_steps:
            raise RuntimeError(
                f"episode already truncated at max_steps={self.config.max_steps}; call reset()"
            )
        action = np.asarray(action, dtype=np.float32).reshape(-1)
        if action.shape != (ACTION_DIM,):
            raise ValueError(
                f"MetaWorld actions are ({ACTION_DIM},) [dx, dy, dz, grip], got shape {action.shape}"
            )
        if not np.all(np.isfinite(action)):
            raise ValueError(f"non-finite action {action}")
        # MetaWorld clips the xyz part itself; clip the gripper too, as the action space states.
        action = np.clip(action, -1.0, 1.0)
        full_obs, reward, _, truncated, mw_info = self._env.step(action)
        self._full_obs = full_obs
        self._object_state = full_obs[OBJECT_STATE].astype(np.float32)  # step ran mj_forward first
        self._steps += 1
        info = {k: float(v) for k, v in mw_info.items() if k != "success"}
        info["success"] = bool(mw_info["success"])
        truncated = bool(truncated) or self._steps >= self.config.max_steps
        return self._observation(), float(reward), False, truncated, info

    def render(self) -> np.ndarray:
        """(h, w, 3) uint8 image of the first camera (gymnasium's rgb_array convention)."""
        if self._renderer is None:
            raise RuntimeError("this env was built with render_images=False")
        return self._renderer.render(self._env.data, self.camera_names[0])

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self._env.close()

    # ---------------------------------------------------------------- extras
    def expert_action(self) -> np.ndarray:
        """(4,) float32 action of MetaWorld's scripted expert for the current state, in [-1, 1]."""
        if self._full_obs is None:
            raise RuntimeError("call reset() before expert_action()")
        with warnings.catch_warnings():
            # The experts' gains exceed 1 on purpose ("Constant(s) may be too high"); we clip.
            warnings.filterwarnings("ignore", message="Constant", category=UserWarning)
            action = self._expert.get_action(self._full_obs)
        return np.clip(action, -1.0, 1.0).astype(np.float32)

    @property
    def full_observation(self) -> np.ndarray:
        """(39,) float64 MetaWorld observation: hand, gripper, objects, previous frame, goal."""
        if self._full_obs is None:
            raise RuntimeError("call reset() first")
        return self._full_obs.copy()

    def object_and_goal(self) -> tuple[np.ndarray, np.ndarray]:
        """(3,) first-object position and (3,) goal position of the current layout."""
        obs = self.full_observation
        return obs[4:7].copy(), obs[36:39].copy()

    def object_state(self) -> np.ndarray:
        """(14,) float32 poses of the task's objects now: MetaWorld's obs[4:18] (see `OBJECT_STATE`)."""
        if self._object_state is None:
            raise RuntimeError("call reset() first")
        return self._object_state.copy()

    def _objects_now(self) -> np.ndarray:
        """obs[4:18] of the state as it is now. At reset MetaWorld's own observation can hold the
        previous layout's objects (it places some of them after its last mj_forward: faucet-open's
        faucet up to 7 cm off), so this recomputes the kinematics from qpos and the model first
        (mj_kinematics: positions only, so the physics is untouched; a full mj_forward would move the
        next steps by ~1e-15 through the solver's warm start) and reads the objects again, clipped
        as MetaWorld clips its observation. After a step MetaWorld's obs[4:18] is already this."""
        env = self._env
        mujoco.mj_kinematics(env.model, env.data)
        space = env.sawyer_observation_space
        now = env._get_curr_obs_combined_no_goal()[OBJECT_STATE]
        return np.clip(now, space.low[OBJECT_STATE], space.high[OBJECT_STATE]).astype(np.float32)

    def sim_state(self) -> np.ndarray:
        """(nq + nv,) float64 MuJoCo qpos then qvel: enough to restore the physics state."""
        data = self._env.data
        return np.concatenate([data.qpos, data.qvel]).astype(np.float64)

    @property
    def mujoco_model(self):
        return self._env.model

    @property
    def mujoco_data(self):
        return self._env.data

    def render_camera(self, camera: str) -> np.ndarray:
        if self._renderer is None:
            raise RuntimeError("this env was built with render_images=False")
        return self._renderer.render(self._env.data, camera)

    def set_render(self, on: bool) -> None:
        """Whether the next observations carry images (closed-loop evaluation skips the frames no
        plan will read; `images` is then an empty dict). Resets always render."""
        self._render_next = bool(on)

    def _observation(self) -> dict[str, Any]:
        images = {}
        if self._renderer is not None and self._render_next:
            # MetaWorld places the layout's objects (body_pos / qpos) after its last mj_forward, so
            # without this the reset frame shows the previous layout's geoms (up to 12 cm off for
            # the peg's box); after a step it makes the frame show the state in qpos exactly.
            mujoco.mj_forward(self._env.model, self._env.data)
            images = {cam: self._renderer.render(self._env.data, cam) for cam in self.camera_names}
        return {
            "images": images,
            "state": self._full_obs[:STATE_DIM].astype(np.float32),
            "object_state": self._object_state.copy(),
            "instruction": self.instruction,
        }
