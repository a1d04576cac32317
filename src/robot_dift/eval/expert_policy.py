"""MetaWorld's scripted experts behind the `VisuomotorPolicy` protocol: an oracle upper bound.

Driving the experts through the same closed loop as any learned policy checks the evaluation
itself (observation history, chunked execution, success detection, tables) against a policy
whose success rate is known to be high, and gives the ceiling a learned policy is compared to:

    robot-dift eval --policy scripted-expert --suite mw-24 --episodes 50 --out runs/expert

The experts need privileged state (object and goal positions), so this policy declares
`use_env_state = True` and the rollout adds `OBS_ENV_STATE` (B, To, 39): MetaWorld's full
goal-observable observation. Learned policies never receive that key. With chunks longer than
one step the expert's action is held for the chunk (open loop), as a chunked policy's would be.
"""

from __future__ import annotations

import warnings

import numpy as np
import torch

# OBS_ENV_STATE: privileged simulator state, added to the observation batch only for policies that
# declare `use_env_state = True` (oracles, state-based baselines). (B, To, Dz) float32.
from robot_dift.constants import OBS_ENV_STATE, TASK
from robot_dift.sim.instructions import task_of_instruction


class ScriptedExpertPolicy:
    """Implements `robot_dift.policy.interface.VisuomotorPolicy` for MetaWorld tasks."""

    use_env_state = True
    use_state = False
    action_dim = 4

    def __init__(
        self,
        n_action_steps: int = 1,
        n_obs_steps: int = 1,
        camera_names: tuple[str, ...] = ("corner", "gripperPOV"),
        image_size: int = 64,
    ):
        if n_action_steps < 1 or n_obs_steps < 1:
            raise ValueError(
                f"need n_action_steps >= 1 and n_obs_steps >= 1, got {n_action_steps=}, {n_obs_steps=}"
            )
        self.n_action_steps = n_action_steps
        self.n_obs_steps = n_obs_steps
        self.horizon = n_obs_steps - 1 + n_action_steps
        self.camera_names = tuple(camera_names)
        self.image_size = image_size
        self._experts: dict[str, object] = {}

    def reset(self) -> None:
        """The experts are memoryless."""

    def _expert(self, instruction: str):
        from metaworld.policies import ENV_POLICY_MAP  # lazy: heavy dependency (metaworld/mujoco)

        task = task_of_instruction(instruction)
        if task not in self._experts:
            self._experts[task] = ENV_POLICY_MAP[task]()
        return self._experts[task]

    def predict_trajectory(self, obs: dict, generator: torch.Generator | None = None) -> torch.Tensor:
        """(B, H, Da): the expert's action for the last observed state, held over the horizon."""
        if OBS_ENV_STATE not in obs:
            raise KeyError(f"ScriptedExpertPolicy needs {OBS_ENV_STATE!r} in the batch (privileged state)")
        state = obs[OBS_ENV_STATE]  # (B, To, 39)
        actions = []
        for b, instruction in enumerate(obs[TASK]):
            with warnings.catch_warnings():
                warnings.filterwarnings("ignore", message="Constant", category=UserWarning)
                a = self._expert(instruction).get_action(np.asarray(state[b, -1], dtype=np.float64))
            actions.append(np.clip(a, -1.0, 1.0))
        a = torch.as_tensor(np.stack(actions), dtype=torch.float32)  # (B, Da)
        return a[:, None, :].expand(-1, self.horizon, -1).contiguous()  # (B, H, Da)

    def predict_action_chunk(self, obs: dict, generator: torch.Generator | None = None) -> torch.Tensor:
        start = self.n_obs_steps - 1
        return self.predict_trajectory(obs, generator)[:, start : start + self.n_action_steps]  # (B, Ta, Da)
