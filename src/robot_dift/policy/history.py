"""The observation history of one episode: the last To frames, first-frame padding, pad mask, batch.

Closed-loop evaluation, the policy server and `InferenceSession` keep one `ObservationHistory` per
episode (per connection on the server), so the three build the policy's observation batch the same
way, as Diffusion Policy does:

    history = ObservationHistory.for_policy(policy)
    history.append({"corner": (h, w, 3) uint8, "gripperPOV": ...}, state=(Ds,))   # every control step
    batch = history.batch("press the button")       # OBS_IMAGES (1, To, V, 3, h, w), TASK, OBS_IS_PAD, ...
    batch = collate([h1, h2, h3], ["task 1", "task 2", "task 3"])                   # (B, To, ...)

At the start of an episode the first frame fills all To slots (pad_before = To - 1) and
OBS_IS_PAD marks the repeated slots. Each `Frame` keeps the embeddings a policy computed for it
(per instruction), so a frame that stays in the window across several plans is embedded once
(`RobotDiftPolicy.plan`).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from robot_dift.constants import OBS_ENV_STATE, OBS_IMAGES, OBS_IS_PAD, OBS_STATE, TASK


@dataclass(eq=False)
class Frame:
    """One control step's observation, in the policy's camera order."""

    images: torch.Tensor  # (V, 3, h, w) uint8
    state: torch.Tensor | None = None  # (Ds,) float32, proprioception
    env_state: torch.Tensor | None = None  # (Dz,) float32, privileged simulator state (oracles only)
    embeddings: dict[str, torch.Tensor] = field(default_factory=dict)  # instruction -> (E,) embedding


def frames_from_cameras(images: Mapping[str, Any], camera_names: Sequence[str]) -> torch.Tensor:
    """{camera: (h, w, 3) uint8 array or tensor} -> (V, 3, h, w) uint8 tensor in `camera_names` order."""
    if not isinstance(images, Mapping):
        raise TypeError(
            f"images must be a mapping camera_name -> (h, w, 3) uint8; got {type(images).__name__}"
        )
    camera_names = tuple(camera_names)
    missing = [c for c in camera_names if c not in images]
    extra = [c for c in images if c not in camera_names]
    if missing or extra:
        raise KeyError(
            f"cameras {sorted(images)} do not match the policy's {list(camera_names)} "
            f"(missing {missing}, unexpected {extra[:8]})"
        )
    views = []
    for cam in camera_names:
        img = images[cam]
        img = (
            torch.from_numpy(np.ascontiguousarray(img))
            if isinstance(img, np.ndarray)
            else torch.as_tensor(img)
        )
        if img.dtype != torch.uint8 or img.ndim != 3 or img.shape[-1] != 3:
            raise ValueError(f"camera {cam!r}: expected (h, w, 3) uint8, got {tuple(img.shape)} {img.dtype}")
        views.append(img.permute(2, 0, 1))  # (3, h, w)
    shapes = {tuple(v.shape) for v in views}
    if len(shapes) != 1:
        raise ValueError(f"all cameras must have the same image shape; got {sorted(shapes)}")
    return torch.stack(views).contiguous()  # (V, 3, h, w)


def _vector(value: Any, name: str, dim: int | None) -> torch.Tensor:
    """A finite 1-D float32 vector of length `dim` (any length when dim is None)."""
    v = torch.as_tensor(np.asarray(value, dtype=np.float32))
    if v.ndim != 1 or (dim is not None and v.shape[0] != dim) or v.numel() == 0:
        want = f"({dim},)" if dim is not None else "(D,) with D >= 1"
        raise ValueError(f"{name} must have shape {want}; got {tuple(v.shape)}")
    if not torch.isfinite(v).all():
        bad = torch.nonzero(~torch.isfinite(v)).flatten().tolist()
        raise ValueError(f"{name} holds NaN or inf at indices {bad[:8]}; all entries must be finite")
    return v


class ObservationHistory:
    """The last `n_obs_steps` (To) frames of one episode, padded before with the first frame."""

    def __init__(
        self,
        n_obs_steps: int,
        camera_names: Sequence[str],
        use_state: bool = False,
        state_dim: int | None = None,
        use_env_state: bool = False,
    ):
        if n_obs_steps < 1:
            raise ValueError(f"n_obs_steps must be >= 1, got {n_obs_steps=}")
        if not camera_names:
            raise ValueError("camera_names is empty; a history needs at least one camera")
        self.n_obs_steps = int(n_obs_steps)
        self.camera_names = tuple(camera_names)
        self.use_state = bool(use_state)
        self.state_dim = int(state_dim) if state_dim else None
        self.use_env_state = bool(use_env_state)
        self._frames: deque[Frame] = deque(maxlen=self.n_obs_steps)
        self.observed = 0  # frames appended since the last reset

    @classmethod
    def for_policy(cls, policy: Any) -> ObservationHistory:
        """A history shaped for a `VisuomotorPolicy` (its To, cameras, state and privileged-state needs)."""
        state_dim = getattr(policy, "state_dim", None)
        if state_dim is None:
            state_dim = getattr(getattr(policy, "config", None), "state_dim", None)
        return cls(
            int(policy.n_obs_steps),
            tuple(policy.camera_names),
            bool(policy.use_state),
            state_dim,
            bool(getattr(policy, "use_env_state", False)),
        )

    def reset(self) -> None:
        """Forget the episode: the next frame starts a new one (and fills the window again)."""
        self._frames.clear()
        self.observed = 0

    def append(
        self,
        images: Mapping[str, Any] | torch.Tensor | np.ndarray,
        state: Any = None,
        env_state: Any = None,
    ) -> Frame:
        """Add the newest observation.

        images: {camera: (h, w, 3) uint8} or an already ordered (V, 3, h, w) uint8 tensor.
        state: (Ds,) when the policy uses proprioception (ignored otherwise); env_state: (Dz,)
        privileged state when the policy declares `use_env_state`.
        """
        if isinstance(images, Mapping):
            frames = frames_from_cameras(images, self.camera_names)
        else:
            frames = torch.as_tensor(images)
            if (
                frames.dtype != torch.uint8
                or frames.ndim != 4
                or tuple(frames.shape[:2])
                != (
                    len(self.camera_names),
                    3,
                )
            ):
                raise ValueError(
                    f"images must be (V={len(self.camera_names)}, 3, h, w) uint8; got "
                    f"{tuple(frames.shape)} {frames.dtype}"
                )
        if self._frames and self._frames[-1].images.shape != frames.shape:
            raise ValueError(
                f"image shape changed within an episode ({tuple(self._frames[-1].images.shape)} -> "
                f"{tuple(frames.shape)}); reset the history to start a new episode"
            )
        state_t = None
        if self.use_state:
            if state is None:
                raise ValueError(f"this policy uses proprioception: give the state ({self.state_dim},)")
            state_t = _vector(state, "state", self.state_dim)
        env_t = None
        if self.use_env_state:
            if env_state is None:
                raise ValueError("this policy needs privileged simulator state: give env_state (Dz,)")
            env_t = _vector(env_state, "env_state", None)
        frame = Frame(frames, state_t, env_t)
        if not self._frames:
            self._frames.extend([frame] * self.n_obs_steps)  # pad_before: repeat the first frame
        else:
            self._frames.append(frame)
        self.observed += 1
        return frame

    def __len__(self) -> int:
        """Real (not padded) frames in the window."""
        return min(self.observed, self.n_obs_steps)

    @property
    def window(self) -> list[Frame]:
        """The To frames the policy conditions on, oldest first (padding slots repeat the first frame)."""
        if not self._frames:
            raise RuntimeError("no observation yet: append a frame before asking for the window")
        return list(self._frames)

    @property
    def n_pad(self) -> int:
        return self.n_obs_steps - len(self)

    def batch(self, task: str) -> dict[str, Any]:
        """The observation batch (B = 1) of the current window; see `collate`."""
        return collate([self], [task])


def collate(histories: Sequence[ObservationHistory], tasks: Sequence[str]) -> dict[str, Any]:
    """Observation batch of B histories (keys from robot_dift.constants):

    OBS_IMAGES (B, To, V, 3, h, w) uint8, TASK [B str], OBS_IS_PAD (B, To) bool, and OBS_STATE
    (B, To, Ds) / OBS_ENV_STATE (B, To, Dz) float32 when the histories carry them.
    """
    if len(histories) != len(tasks) or not histories:
        raise ValueError(f"need one task per history; got {len(histories)} histories, {len(tasks)} tasks")
    for task in tasks:
        if not isinstance(task, str):
            raise TypeError(f"each task must be one instruction string; got {type(task).__name__}")
    windows = [h.window for h in histories]
    first = histories[0]
    batch: dict[str, Any] = {
        OBS_IMAGES: torch.stack([torch.stack([f.images for f in w]) for w in windows]),  # (B, To, V, 3, h, w)
        TASK: list(tasks),
        OBS_IS_PAD: torch.stack([torch.arange(h.n_obs_steps) < h.n_pad for h in histories]),  # (B, To)
    }
    if first.use_state:
        batch[OBS_STATE] = torch.stack([torch.stack([f.state for f in w]) for w in windows])  # (B, To, Ds)
    if first.use_env_state:
        batch[OBS_ENV_STATE] = torch.stack([torch.stack([f.env_state for f in w]) for w in windows])
    return batch
