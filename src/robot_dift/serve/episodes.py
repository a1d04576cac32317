"""One connection's episode: its observation history, its sampling noise, and where episodes begin.

Each connection (one robot) owns a `Session`: an `ObservationHistory` (the last To frames, padded
before with the first frame, the same class closed-loop evaluation and `InferenceSession` use)
and a torch generator for the policy's sampling noise. A new episode - history emptied, generator
re-seeded (with `--seed`, the same seed at every episode start) - begins:

  - at the connection's first frame;
  - at a request carrying "reset": True (with a frame, or alone);
  - with `reset_after_idle_s` set: at a frame that arrives more than that many seconds after the
    server's previous reply on this connection (the idle gap excludes the server's own compute).

openpi-client's `WebsocketClientPolicy.reset()` sends nothing, so without one of these a new
episode on the same connection would silently inherit the previous episode's frames and noise
state. The session therefore warns - once per connection, in the server log and as a "warning"
string in the reply - when a frame that does not start an episode looks like the start of one:

  - it arrives more than `warn_idle_s` seconds after the previous reply (a robot between episodes
    is reset by a person or a script; a control loop re-plans every Ta steps, well under a second);
  - its prompt differs from the previous frame's (a new instruction is a new task).

Image or state jumps were considered and left out: a chunk-broker client re-plans Ta = 8 steps
apart, and the arm moves as much in 8 steps as across a reset, so no fixed threshold separates
the two. The warning is a safety net; the guarantees are "reset": True, `reset_after_idle_s` and
the stateless mode (each request carries its frames; see robot_dift.serve.server).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch

from robot_dift.policy.history import ObservationHistory
from robot_dift.serve.protocol import Observation, ObservationError, PolicySpec
from robot_dift.serve.wire import short_repr

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class EpisodeRules:
    reset_after_idle_s: float | None = None  # an idle gap longer than this starts a new episode
    warn_idle_s: float | None = 5.0  # an idle gap longer than this (and no reset) draws the warning


def new_history(spec: PolicySpec) -> ObservationHistory:
    return ObservationHistory(spec.n_obs_steps, spec.camera_names, spec.use_state, spec.state_dim)


def append_frames(history: ObservationHistory, obs: Observation) -> None:
    """Append the request's K frames (oldest first) to `history`; bad state layouts are refused."""
    assert obs.frames is not None
    for k in range(obs.frames.shape[0]):
        state = obs.states[k] if obs.states is not None else None
        if history.use_state and history.observed and state is not None:
            prev = history.window[-1].state
            if prev is not None and prev.shape != state.shape:
                raise ObservationError(
                    f"'state' changed from {tuple(prev.shape)} to {tuple(state.shape)} within an episode; "
                    f"send the same layout every step or start a new episode with 'reset': True"
                )
        try:
            history.append(obs.frames[k], state)
        except (ValueError, KeyError) as err:
            raise ObservationError(str(err)) from None


class Session:
    """The episode state of one connection."""

    def __init__(
        self, spec: PolicySpec, new_generator: Callable[[], torch.Generator], rules: EpisodeRules, peer: Any
    ) -> None:
        self.history = new_history(spec)
        self.generator: torch.Generator | None = None
        self.rules = rules
        self.peer = peer
        self._new_generator = new_generator
        self._fresh = True  # the next frame starts an episode
        self._prompt: str | None = None
        self.last_reply: float | None = None  # time.monotonic() when the last reply was sent
        self.warned = False
        self.episodes = 0
        self.idle_resets = 0

    def reset(self) -> None:
        """An explicit episode boundary ("reset": True alone): the next frame starts an episode."""
        self.history.reset()
        self._fresh = True

    def observe(self, obs: Observation, now: float) -> tuple[str | None, str | None]:
        """Record the request's frame; returns (why it started an episode or None, warning or None).

        The reason is "connection" (its first frame), "reset" (asked for) or "idle" (reset_after_idle_s)."""
        idle = None if self.last_reply is None else now - self.last_reply
        rules = self.rules
        started = None
        if obs.reset:
            started = "reset"
        elif self._fresh:
            started = "connection" if self.episodes == 0 else "reset"
        elif rules.reset_after_idle_s is not None and idle is not None and idle > rules.reset_after_idle_s:
            started = "idle"
            logger.info(
                "%s: %.1f s idle > reset_after_idle_s=%g: new episode",
                self.peer,
                idle,
                rules.reset_after_idle_s,
            )
        warning = None
        if started is not None:
            self.history.reset()
            self.generator = self._new_generator()
            self._fresh = True  # until this frame is in
        elif not self.warned:
            signs = []
            if rules.warn_idle_s is not None and idle is not None and idle > rules.warn_idle_s:
                signs.append(
                    f"{idle:.1f} s passed since the previous reply (warn_idle_s={rules.warn_idle_s:g})"
                )
            if obs.prompt != self._prompt:
                signs.append(
                    f"the prompt changed from {short_repr(self._prompt)} to {short_repr(obs.prompt)}"
                )
            if signs:
                self.warned = True
                warning = (
                    f"this looks like a new episode ({'; '.join(signs)}) but no 'reset': True was sent, so "
                    f"the server kept the previous frames and sampling state. Send 'reset': True with an "
                    f"episode's first observation, or start the server with --reset-after-idle S or "
                    f"--stateless. This warning is given once per connection."
                )
                logger.warning("%s: %s", self.peer, warning)
        append_frames(self.history, obs)  # a refused frame leaves a started episode waiting for its first
        if started is not None:
            self.episodes += 1
            self.idle_resets += started == "idle"
            self._fresh = False
        self._prompt = obs.prompt
        return started, warning
