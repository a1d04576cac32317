"""What a request may hold, how it is checked, and the bounded error text the server answers with.

`parse_observation` turns one decoded request into an `Observation` (frames in the policy's
camera order, as tensors ready for `ObservationHistory.append`) or raises `ObservationError`
naming the bad key or value. Every error text is short by construction (names are cut to 48
characters, long listings become counts) and `error_frame` bounds the whole reply in bytes, so a
large or hostile request never gets a large reply.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from robot_dift.serve.wire import cut, short_repr

PROTOCOL = "robot-dift-policy/1 (openpi msgpack-numpy)"
REQUEST_KEYS = ("images", "prompt", "state", "reset", "infer")
_LISTED = 4  # names an error lists before it gives a count instead


class ObservationError(ValueError):
    """A request the server refuses; the text names the bad key or value and what is allowed."""


@dataclass(frozen=True)
class PolicySpec:
    """What the server checks requests against, read once from the policy."""

    name: str
    camera_names: tuple[str, ...]
    image_size: int
    n_obs_steps: int
    horizon: int
    n_action_steps: int
    action_dim: int
    use_state: bool
    state_dim: int | None

    @classmethod
    def from_policy(cls, policy: Any) -> PolicySpec:
        missing = [
            a
            for a in (
                "camera_names",
                "image_size",
                "n_obs_steps",
                "horizon",
                "n_action_steps",
                "action_dim",
                "use_state",
            )
            if not hasattr(policy, a)
        ]
        if missing or not callable(getattr(policy, "predict_trajectory", None)):
            raise TypeError(
                f"{type(policy).__name__} does not implement VisuomotorPolicy "
                f"(missing {missing or ['predict_trajectory']}); see robot_dift/policy/interface.py"
            )
        if getattr(policy, "use_env_state", False):
            raise ValueError(
                f"{type(policy).__name__} conditions on privileged simulator state (use_env_state), "
                f"which a robot cannot send; serve a policy trained without it"
            )
        # Ds is not part of the protocol: read it from the policy or its config where it is declared
        state_dim = getattr(policy, "state_dim", None)
        if state_dim is None:
            state_dim = getattr(getattr(policy, "config", None), "state_dim", None)
        spec = cls(
            name=str(getattr(policy, "name", type(policy).__name__)),
            camera_names=tuple(policy.camera_names),
            image_size=int(policy.image_size),
            n_obs_steps=int(policy.n_obs_steps),
            horizon=int(policy.horizon),
            n_action_steps=int(policy.n_action_steps),
            action_dim=int(policy.action_dim),
            use_state=bool(policy.use_state),
            state_dim=int(state_dim) if state_dim else None,
        )
        if not 1 <= spec.n_obs_steps <= spec.horizon:
            raise ValueError(f"policy has n_obs_steps={spec.n_obs_steps} > horizon={spec.horizon}")
        if not spec.camera_names:
            raise ValueError("policy has no camera_names")
        return spec

    @property
    def actions_start_index(self) -> int:
        return self.n_obs_steps - 1

    @property
    def actions_length(self) -> int:
        return self.horizon - self.n_obs_steps + 1


@dataclass(frozen=True)
class Observation:
    """One validated request. K = 1 frame per request, or 1..To frames in stateless mode."""

    frames: torch.Tensor | None  # (K, V, 3, h, w) uint8, views in the policy's camera order; None: reset only
    states: torch.Tensor | None  # (K, Ds) float32, or None
    prompt: str | None
    reset: bool
    infer: bool


def describe(value: Any) -> str:
    """A short description of a value's type (and an array's dtype and shape)."""
    if isinstance(value, np.ndarray):
        return cut(f"array {value.dtype} {value.shape}", 120)
    return type(value).__name__


def names(values: Any, limit: int = _LISTED) -> str:
    """'a', 'b' for a few names, or "N names: 'a', 'b', ... " with a count for many; each name cut."""
    values = list(values)
    shown = ", ".join(short_repr(v) for v in values[:limit])
    if len(values) <= limit:
        return f"[{shown}]"
    return f"{len(values)} names, the first {limit}: [{shown}, ...]"


def error_frame(message: str, max_bytes: int) -> str:
    """The error reply: a JSON text frame {"error": message} of at most `max_bytes` bytes."""
    frame = json.dumps({"error": message})  # ensure_ascii: len(frame) is its size in bytes
    if len(frame) <= max_bytes:
        return frame
    suffix = f" ... [cut to {max_bytes} bytes; {len(message)} characters in all]"

    def cut_frame(n: int) -> str:
        return json.dumps({"error": message[:n] + suffix})

    lo, hi = 0, min(len(message), max_bytes)  # every character costs at least one byte
    while lo < hi:  # the longest prefix that fits
        mid = (lo + hi + 1) // 2
        if len(cut_frame(mid)) <= max_bytes:
            lo = mid
        else:
            hi = mid - 1
    return cut_frame(lo)


def _parse_flag(msg: dict, key: str, default: bool) -> bool:
    value = msg.get(key, default)
    if not isinstance(value, (bool, np.bool_)):
        raise ObservationError(f"{key!r} must be a bool, got {describe(value)}")
    return bool(value)


def _parse_image(cam: str, img: Any, size: int, max_frames: int) -> np.ndarray:
    """(K, h, w, 3) uint8 with K = 1 for an (h, w, 3) image; stacks of 1..max_frames in stateless mode."""
    want = (size, size, 3)
    name = short_repr(cam)
    if not isinstance(img, np.ndarray):
        raise ObservationError(f"images[{name}] must be a uint8 array of shape {want}, got {describe(img)}")
    if img.dtype != np.uint8:
        hint = " (scale float images in [0, 1] by 255 and cast)" if img.dtype.kind == "f" else ""
        raise ObservationError(f"images[{name}] has dtype {img.dtype}; expected uint8 (0..255){hint}")
    if img.shape == want:
        return img[None]
    if img.ndim == 4 and img.shape[1:] == want:
        if max_frames == 1:
            raise ObservationError(
                f"images[{name}] is a stack of {img.shape[0]} frames {img.shape}; this server keeps the "
                f"frame history itself, send one {want} frame per request (stacks need a server started "
                f"with --stateless)"
            )
        if 1 <= img.shape[0] <= max_frames:
            return img
        raise ObservationError(
            f"images[{name}] stacks {img.shape[0]} frames; send 1..{max_frames} (To) frames, oldest first"
        )
    shape = cut(str(img.shape), 120)
    if img.shape == (3, size, size):
        hint = ": it looks channel-first, transpose to (h, w, 3)"
    elif img.ndim == 3 and img.shape[-1] == 3:
        hint = f": resize to {size}x{size} on the client (e.g. openpi_client.image_tools.resize_with_pad)"
    else:
        hint = ""
    stack = f" or (K, {size}, {size}, 3) with K in 1..{max_frames}" if max_frames > 1 else ""
    raise ObservationError(
        f"images[{name}] has shape {shape}; expected {want} (height, width, RGB){stack}{hint}"
    )


def _parse_state(value: Any, spec: PolicySpec, n_frames: int, stacked: bool) -> np.ndarray:
    """(K, Ds) float32 from a (Ds,) vector (K = 1) or, in stateless mode (`stacked`), a (K, Ds) stack."""
    if isinstance(value, (list, tuple)):
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
            raise ObservationError("'state' given as a list must hold only numbers")
        value = np.asarray(value, dtype=np.float64)
    if not isinstance(value, np.ndarray) or value.dtype.kind not in "fiu":
        raise ObservationError(f"'state' must be a 1-D float array (Ds,), got {describe(value)}")
    if value.ndim == 1 and n_frames == 1:
        value = value[None]
    elif not (value.ndim == 2 and value.shape[0] == n_frames and stacked):
        want = "1-D array (Ds,)" if not stacked else f"array ({n_frames}, Ds), one row per frame sent"
        if stacked and n_frames == 1:
            want += " (or (Ds,))"
        raise ObservationError(f"'state' must be a non-empty {want}, got shape {cut(str(value.shape), 120)}")
    if value.shape[1] == 0:
        raise ObservationError("'state' is empty; send the Ds proprioceptive values")
    if spec.state_dim is not None and value.shape[1] != spec.state_dim:
        raise ObservationError(f"'state' has {value.shape[1]} entries; this policy takes {spec.state_dim}")
    state = value.astype(np.float32)
    if not np.isfinite(state).all():
        bad = np.flatnonzero(~np.isfinite(state[-1] if n_frames == 1 else state)).tolist()
        raise ObservationError(f"'state' holds NaN or inf at indices {bad[:8]}; all entries must be finite")
    return state


def parse_observation(msg: Any, spec: PolicySpec, max_prompt_chars: int, max_frames: int = 1) -> Observation:
    """Validate one decoded request against the policy; raises `ObservationError` naming the problem.

    max_frames: 1 for a server that keeps the history (one frame per request); To in stateless mode,
    where each camera may send a (K, h, w, 3) stack of its last K <= To frames, oldest first.
    """
    if not isinstance(msg, dict):
        raise ObservationError(f"a request must be a map (dict), got {describe(msg)}")
    bad_keys = [k for k in msg if not isinstance(k, str) or k not in REQUEST_KEYS]
    if bad_keys:
        raise ObservationError(f"unknown request keys {names(bad_keys)}; allowed: {list(REQUEST_KEYS)}")
    reset = _parse_flag(msg, "reset", False)
    infer = _parse_flag(msg, "infer", True)
    if reset and not ({"images", "prompt", "state"} & msg.keys()):
        if "infer" in msg:
            raise ObservationError("a reset-only request (no images) cannot carry 'infer'")
        return Observation(frames=None, states=None, prompt=None, reset=True, infer=False)
    if not infer and max_frames > 1:
        raise ObservationError(
            "'infer': False records a frame, but this server is stateless (--stateless) and keeps no "
            "frames: send the last To frames as (K, h, w, 3) stacks with the request that plans"
        )

    for key in ("images", "prompt"):
        if key not in msg:
            raise ObservationError(
                f"missing key {key!r}; a request needs 'images' (a map camera -> (h, w, 3) uint8) and "
                f"'prompt' (str), or is {{'reset': True}} alone"
            )
    images = msg["images"]
    if not isinstance(images, dict):
        raise ObservationError(
            f"'images' must be a map camera_name -> (h, w, 3) uint8, got {describe(images)}"
        )
    missing = [c for c in spec.camera_names if c not in images]
    unknown = [c for c in images if c not in spec.camera_names]
    if missing or unknown:
        parts = []
        if missing:
            parts.append(f"missing cameras {names(missing, 8)}")
        if unknown:
            parts.append(f"unknown cameras {names(unknown)}")
        raise ObservationError(
            f"'images': {', '.join(parts)}; this policy takes {names(spec.camera_names, 8)}"
        )
    views = [_parse_image(cam, images[cam], spec.image_size, max_frames) for cam in spec.camera_names]
    n_frames = views[0].shape[0]
    if any(v.shape[0] != n_frames for v in views):
        counts = {cam: v.shape[0] for cam, v in zip(spec.camera_names, views, strict=True)}
        raise ObservationError(
            f"every camera must send the same number of frames; got {cut(str(counts), 300)}"
        )

    prompt = msg["prompt"]
    if not isinstance(prompt, str):
        raise ObservationError(f"'prompt' must be a str (the instruction), got {describe(prompt)}")
    if len(prompt) > max_prompt_chars:
        raise ObservationError(f"'prompt' has {len(prompt)} characters; at most {max_prompt_chars}")

    state = _parse_state(msg["state"], spec, n_frames, max_frames > 1) if "state" in msg else None
    if spec.use_state and state is None:
        raise ObservationError(
            "missing key 'state': this policy uses proprioception, send 'state' (Ds,) every step"
        )
    frames = torch.from_numpy(np.stack(views, axis=1)).permute(0, 1, 4, 2, 3).contiguous()  # (K, V, 3, h, w)
    states = torch.from_numpy(state) if state is not None else None  # (K, Ds)
    return Observation(frames=frames, states=states, prompt=prompt, reset=reset, infer=infer)
