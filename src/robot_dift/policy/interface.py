"""The contract between a visuomotor policy and everything that drives it (evaluation, serving).

Any policy - Robot-DIFT, a baseline encoder swap, a scripted expert wrapped for testing - is
driven through this protocol, so closed-loop evaluation and the server never know which one
they run.

Observation batch (keys from `robot_dift.constants`):
    OBS_IMAGES: (B, To, V, 3, h, w) uint8 tensor, views ordered as `camera_names`
    OBS_STATE:  (B, To, Ds) float32 tensor, only when `use_state`
    TASK:       list[str] of length B
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import torch


@runtime_checkable
class VisuomotorPolicy(Protocol):
    n_obs_steps: int  # To
    horizon: int  # H
    n_action_steps: int  # Ta
    action_dim: int  # Da
    camera_names: tuple[str, ...]
    image_size: int  # square input side in pixels
    use_state: bool

    def reset(self) -> None:
        """Clear any per-episode state (observation history caches)."""

    def predict_action_chunk(self, obs: dict, generator: torch.Generator | None = None) -> torch.Tensor:
        """(B, Ta, Da) raw actions to execute now: predicted indices To-1 .. To-1+Ta-1."""
        ...

    def predict_trajectory(self, obs: dict, generator: torch.Generator | None = None) -> torch.Tensor:
        """(B, H, Da) the whole predicted action trajectory (raw units)."""
        ...


@runtime_checkable
class EvalPreparable(Protocol):
    """A policy with a deployed path of its own that closed-loop evaluation readies once per worker
    (e.g. `RobotDiftPolicy`: cast once, SDPA attention, eval mode, no gradients); any other policy
    is only put in eval mode."""

    def prepare_for_eval(self, dtype: str = "auto") -> object:
        """Ready the deployed path in place at `dtype` ("auto": evaluation's preference where native)."""
        ...
