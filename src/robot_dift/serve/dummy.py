"""A deterministic stand-in policy that implements `VisuomotorPolicy`, for wiring checks.

It lets the server, its clients, the load benchmark and robot-side integration be exercised without
a checkpoint: the actions are a fixed function of the observation, so a test can check that the
images, state and history it sent are the ones the policy saw. It is not a controller.

    a[b, h, d] = tanh(m[b] + s[b] + 0.1 * (d + 1) + 0.01 * h)

where m = mean over the last observed frame's pixels / 255 (all views), s = mean of the last
state (0 without state), h = 0..H-1 the predicted index and d the action dimension.
`compute_ms` adds a fixed cost per call: "sleep" waits (like a forward running on a GPU, the
calling thread idle), "spin" keeps one CPU core busy (like a CPU forward).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Literal

import torch

from robot_dift.constants import OBS_IMAGES, OBS_STATE, TASK

CostKind = Literal["sleep", "spin"]


@dataclass
class DummyPolicyConfig:
    camera_names: tuple[str, ...] = ("corner", "gripperPOV")
    image_size: int = 64
    n_obs_steps: int = 2  # To
    horizon: int = 16  # H
    n_action_steps: int = 8  # Ta
    action_dim: int = 4  # Da
    use_state: bool = False
    state_dim: int = 0  # Ds, > 0 iff use_state
    compute_ms: float = 0.0
    cost_kind: CostKind = "sleep"

    def __post_init__(self) -> None:
        self.camera_names = tuple(self.camera_names)
        if not self.camera_names or len(set(self.camera_names)) != len(self.camera_names):
            raise ValueError(f"camera_names must be non-empty and distinct, got {self.camera_names=}")
        if self.image_size < 1:
            raise ValueError(f"image_size must be >= 1, got {self.image_size=}")
        if not 1 <= self.n_obs_steps <= self.horizon:
            raise ValueError(f"need 1 <= n_obs_steps <= horizon, got {self.n_obs_steps=}, {self.horizon=}")
        if not 1 <= self.n_action_steps <= self.horizon - self.n_obs_steps + 1:
            raise ValueError(
                f"need 1 <= n_action_steps <= horizon - n_obs_steps + 1, got {self.n_action_steps=}, "
                f"{self.horizon=}, {self.n_obs_steps=}"
            )
        if self.action_dim < 1:
            raise ValueError(f"action_dim must be >= 1, got {self.action_dim=}")
        if self.use_state != (self.state_dim > 0):
            raise ValueError(
                f"state_dim must be > 0 exactly when use_state, got {self.use_state=}, {self.state_dim=}"
            )
        if self.compute_ms < 0:
            raise ValueError(f"compute_ms must be >= 0, got {self.compute_ms=}")
        if self.cost_kind not in ("sleep", "spin"):
            raise ValueError(f"cost_kind must be 'sleep' or 'spin', got {self.cost_kind=}")


@dataclass
class DummyPolicy:
    """Implements `robot_dift.policy.interface.VisuomotorPolicy`; see the module docstring."""

    config: DummyPolicyConfig = field(default_factory=DummyPolicyConfig)
    name: str = "dummy"

    def __post_init__(self) -> None:
        c = self.config
        self.camera_names = c.camera_names
        self.image_size = c.image_size
        self.n_obs_steps = c.n_obs_steps
        self.horizon = c.horizon
        self.n_action_steps = c.n_action_steps
        self.action_dim = c.action_dim
        self.use_state = c.use_state
        self.state_dim = c.state_dim
        self.n_calls = 0  # predict_trajectory calls since construction
        self.n_resets = 0
        self.last_obs: dict | None = None  # the last observation batch seen, for tests

    def reset(self) -> None:
        self.n_resets += 1

    def _spend(self) -> None:
        if self.config.compute_ms <= 0:
            return
        if self.config.cost_kind == "sleep":
            time.sleep(self.config.compute_ms / 1000)
            return
        deadline = time.perf_counter() + self.config.compute_ms / 1000
        while time.perf_counter() < deadline:
            pass

    def _check(self, obs: dict) -> tuple[int, int]:
        images = obs[OBS_IMAGES]
        v, s = len(self.camera_names), self.image_size
        if (
            images.dtype != torch.uint8
            or images.ndim != 6
            or tuple(images.shape[1:]) != (self.n_obs_steps, v, 3, s, s)
        ):
            raise ValueError(
                f"{OBS_IMAGES} must be uint8 (B, {self.n_obs_steps}, {v}, 3, {s}, {s}), "
                f"got {images.dtype} {tuple(images.shape)}"
            )
        b = images.shape[0]
        if len(obs[TASK]) != b:
            raise ValueError(f"{TASK} must list {b} instructions, got {len(obs[TASK])}")
        if self.use_state:
            state = obs[OBS_STATE]
            if tuple(state.shape) != (b, self.n_obs_steps, self.state_dim):
                raise ValueError(
                    f"{OBS_STATE} must be (B, {self.n_obs_steps}, {self.state_dim}), got {tuple(state.shape)}"
                )
        return b, v

    def predict_trajectory(self, obs: dict, generator: torch.Generator | None = None) -> torch.Tensor:
        b, _ = self._check(obs)
        self.n_calls += 1
        self.last_obs = obs
        self._spend()
        m = obs[OBS_IMAGES][:, -1].float().mean(dim=(1, 2, 3, 4)) / 255  # (B,)
        s = obs[OBS_STATE][:, -1].float().mean(dim=-1) if self.use_state else torch.zeros(b)  # (B,)
        h = torch.arange(self.horizon, dtype=torch.float32)  # (H,)
        d = torch.arange(self.action_dim, dtype=torch.float32)  # (Da,)
        pre = (m + s)[:, None, None] + 0.1 * (d + 1)[None, None, :] + 0.01 * h[None, :, None]  # (B, H, Da)
        return torch.tanh(pre)

    def predict_action_chunk(self, obs: dict, generator: torch.Generator | None = None) -> torch.Tensor:
        start = self.n_obs_steps - 1
        return self.predict_trajectory(obs, generator)[:, start : start + self.n_action_steps]  # (B, Ta, Da)


def expected_dummy_actions(
    config: DummyPolicyConfig, last_frame_mean: float, last_state_mean: float = 0.0
) -> torch.Tensor:
    """(H, Da) the trajectory `DummyPolicy` predicts for one observation (see the formula above)."""
    h = torch.arange(config.horizon, dtype=torch.float32)[:, None]  # (H, 1)
    d = torch.arange(config.action_dim, dtype=torch.float32)[None, :]  # (1, Da)
    return torch.tanh(last_frame_mean / 255 + last_state_mean + 0.1 * (d + 1) + 0.01 * h)  # (H, Da)
