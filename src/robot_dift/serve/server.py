"""Websocket policy server in the openpi convention: `robot-dift serve --policy DIR --port 8000`.

Protocol (one connection = one robot; every message is msgpack-numpy, see `robot_dift.serve.wire`):

1. On connect the server sends the metadata map (`policy_metadata`): policy_name, camera_names,
   image_size, image_shape [h, w, 3], n_obs_steps (To), horizon (H), n_action_steps (Ta),
   action_dim, use_state, state_dim (or None), actions_start_index (To - 1), actions_length
   (H - To + 1), request_keys, max_message_bytes, protocol.
2. Each request is one observation of the *current* control step:
       {"images": {camera_name: (h, w, 3) uint8 RGB, ... one per metadata camera_names},
        "prompt": str,                      # the language instruction (may be "")
        "state": (Ds,) float,               # optional; required when use_state
        "reset": bool,                      # optional; True = first frame of a new episode
        "infer": bool}                      # optional, default True; False = only record the frame
   The server keeps the last To frames per connection. At an episode start (a new connection or
   "reset": True) the history holds one frame, which is repeated to fill To slots (Diffusion
   Policy's convention: pad before with the first observation; OBS_IS_PAD marks those slots),
   exactly as closed-loop evaluation (robot_dift.eval.rollout) builds its batches.
3. The reply to an inference request is
       {"actions": (H - To + 1, action_dim) float32,
        "server_timing": {"decode_ms", "queue_ms", "infer_ms", "total_ms", "prev_total_ms"?}}
   `actions[0]` is the action for the current step: the policy predicts H actions for indices
   0..H-1 of its window, whose index To-1 is the newest observation, and the server returns
   indices To-1..H-1. An action-chunk broker executes the first Ta (8) and then re-plans.
   A request with "infer": False gets {"observed": True, "history": n, "server_timing": {...}};
   {"reset": True} alone gets {"reset": True}.
4. Any bad request gets an error reply and the connection keeps serving. The error reply is a
   *text* frame holding JSON {"error": "<what is wrong>"}: openpi-client's WebsocketClientPolicy
   raises RuntimeError on a text frame, so its users see the message instead of a dict without
   actions. Messages above `max_message_bytes` get such an error; above
   `hard_max_message_bytes` the websocket layer closes that connection with code 1009 and a reason
   naming the limit (the frame is refused from its header, never buffered).

openpi-client's WebsocketClientPolicy.reset() sends nothing and its ActionChunkBroker only sends
the observations it re-plans on. With To > 1 its users should send "reset": True in an episode's
first observation and "infer": False observations for the To-1 steps before each re-plan;
`robot_dift.serve.client.ActionChunkBroker` does both.

The policy runs in a worker thread (`asyncio.to_thread`) under one lock, so the event loop keeps
answering other connections, pings and /healthz (HTTP 200) while a forward runs. Because one policy
object serves every connection, `policy.reset()` is called whenever the connection it serves
changes, so no per-episode cache inside the policy leaks from one robot to another. With
`ServerConfig.seed` (`--seed`) each episode draws its sampling noise from its own generator seeded
at the episode start, so the same observations give the same actions whatever else is served.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import contextlib
import dataclasses
import http
import json
import logging
import math
import signal
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import websockets
from websockets.asyncio.server import Server, ServerConnection, serve

from robot_dift.serve import wire

logger = logging.getLogger(__name__)

PROTOCOL = "robot-dift-policy/1 (openpi msgpack-numpy)"
HEALTH_PATH = "/healthz"
REQUEST_KEYS = ("images", "prompt", "state", "reset", "infer")


class ObservationError(ValueError):
    """A request the server refuses; the text names the bad key or value and what is allowed."""


@dataclass(frozen=True)
class ServerConfig:
    max_message_bytes: int = 16 * 2**20  # larger requests get an error reply
    hard_max_message_bytes: int = 64 * 2**20  # larger frames close the connection (code 1009)
    max_prompt_chars: int = 4096
    ping_interval_s: float | None = 20.0  # websocket keep-alive; None disables
    ping_timeout_s: float | None = 60.0  # a CPU forward at paper scale takes seconds
    seed: int | None = None  # seeds the sampling noise per episode: same observations -> same actions

    def __post_init__(self) -> None:
        if self.max_message_bytes < 1024:
            raise ValueError(f"max_message_bytes must be >= 1024, got {self.max_message_bytes=}")
        if self.hard_max_message_bytes < self.max_message_bytes:
            raise ValueError(
                f"hard_max_message_bytes must be >= max_message_bytes, got "
                f"{self.hard_max_message_bytes=}, {self.max_message_bytes=}"
            )
        if self.max_prompt_chars < 0:
            raise ValueError(f"max_prompt_chars must be >= 0, got {self.max_prompt_chars=}")
        if self.seed is not None and self.seed < 0:
            raise ValueError(f"seed must be >= 0 or None, got {self.seed=}")
        for name in ("ping_interval_s", "ping_timeout_s"):
            value = getattr(self, name)
            if value is not None and not value > 0:
                raise ValueError(f"{name} must be > 0 or None, got {value!r}")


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


def policy_metadata(spec: PolicySpec, config: ServerConfig) -> dict[str, Any]:
    """The map sent on connect (openpi: `get_server_metadata()` on the client)."""
    return {
        "protocol": PROTOCOL,
        "policy_name": spec.name,
        "camera_names": list(spec.camera_names),
        "image_size": spec.image_size,
        "image_shape": [spec.image_size, spec.image_size, 3],
        "n_obs_steps": spec.n_obs_steps,
        "horizon": spec.horizon,
        "n_action_steps": spec.n_action_steps,
        "action_dim": spec.action_dim,
        "use_state": spec.use_state,
        "state_dim": spec.state_dim,
        "actions_start_index": spec.actions_start_index,
        "actions_length": spec.actions_length,
        "request_keys": list(REQUEST_KEYS),
        "max_message_bytes": config.max_message_bytes,
    }


@dataclass(frozen=True)
class Observation:
    """One validated request."""

    images: np.ndarray | None  # (V, h, w, 3) uint8 in the policy's camera order; None for reset-only
    prompt: str | None
    state: np.ndarray | None  # (Ds,) float32
    reset: bool
    infer: bool


def _describe(value: Any) -> str:
    if isinstance(value, np.ndarray):
        return f"array {value.dtype} {value.shape}"
    return type(value).__name__


def _parse_flag(msg: dict, key: str, default: bool) -> bool:
    value = msg.get(key, default)
    if not isinstance(value, (bool, np.bool_)):
        raise ObservationError(f"{key!r} must be a bool, got {_describe(value)}")
    return bool(value)


def _parse_image(cam: str, img: Any, size: int) -> np.ndarray:
    want = (size, size, 3)
    if not isinstance(img, np.ndarray):
        raise ObservationError(f"images[{cam!r}] must be a uint8 array of shape {want}, got {_describe(img)}")
    if img.dtype != np.uint8:
        hint = " (scale float images in [0, 1] by 255 and cast)" if img.dtype.kind == "f" else ""
        raise ObservationError(f"images[{cam!r}] has dtype {img.dtype}; expected uint8 (0..255){hint}")
    if img.shape != want:
        if img.shape == (3, size, size):
            hint = ": it looks channel-first, transpose to (h, w, 3)"
        elif img.ndim == 3 and img.shape[-1] == 3:
            hint = f": resize to {size}x{size} on the client (e.g. openpi_client.image_tools.resize_with_pad)"
        else:
            hint = ""
        raise ObservationError(
            f"images[{cam!r}] has shape {img.shape}; expected {want} (height, width, RGB){hint}"
        )
    return img


def _parse_state(value: Any, spec: PolicySpec) -> np.ndarray:
    if isinstance(value, (list, tuple)):
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
            raise ObservationError("'state' given as a list must hold only numbers")
        value = np.asarray(value, dtype=np.float64)
    if not isinstance(value, np.ndarray) or value.dtype.kind not in "fiu":
        raise ObservationError(f"'state' must be a 1-D float array (Ds,), got {_describe(value)}")
    if value.ndim != 1 or value.size == 0:
        raise ObservationError(f"'state' must be a non-empty 1-D array (Ds,), got shape {value.shape}")
    if spec.state_dim is not None and value.shape[0] != spec.state_dim:
        raise ObservationError(f"'state' has {value.shape[0]} entries; this policy takes {spec.state_dim}")
    state = value.astype(np.float32)
    if not np.isfinite(state).all():
        bad = np.flatnonzero(~np.isfinite(state)).tolist()
        raise ObservationError(f"'state' holds NaN or inf at indices {bad[:8]}; all entries must be finite")
    return state


def parse_observation(msg: Any, spec: PolicySpec, config: ServerConfig) -> Observation:
    """Validate one decoded request against the policy; raises `ObservationError` naming the problem."""
    if not isinstance(msg, dict):
        raise ObservationError(f"a request must be a map (dict), got {_describe(msg)}")
    bad_keys = [k for k in msg if not isinstance(k, str) or k not in REQUEST_KEYS]
    if bad_keys:
        raise ObservationError(f"unknown request keys {bad_keys[:8]!r}; allowed: {list(REQUEST_KEYS)}")
    reset = _parse_flag(msg, "reset", False)
    infer = _parse_flag(msg, "infer", True)
    if reset and not ({"images", "prompt", "state"} & msg.keys()):
        if "infer" in msg:
            raise ObservationError("a reset-only request (no images) cannot carry 'infer'")
        return Observation(images=None, prompt=None, state=None, reset=True, infer=False)

    for key in ("images", "prompt"):
        if key not in msg:
            raise ObservationError(
                f"missing key {key!r}; a request needs 'images' (a map camera -> (h, w, 3) uint8) and "
                f"'prompt' (str), or is {{'reset': True}} alone"
            )
    images = msg["images"]
    if not isinstance(images, dict):
        raise ObservationError(
            f"'images' must be a map camera_name -> (h, w, 3) uint8, got {_describe(images)}"
        )
    wanted = set(spec.camera_names)
    got = set(images)
    if got != wanted:
        parts = []
        if wanted - got:
            parts.append(f"missing cameras {sorted(wanted - got)}")
        if got - wanted:
            parts.append(f"unknown cameras {sorted(map(repr, got - wanted))}")
        raise ObservationError(f"'images': {', '.join(parts)}; this policy takes {list(spec.camera_names)}")
    views = [_parse_image(cam, images[cam], spec.image_size) for cam in spec.camera_names]

    prompt = msg["prompt"]
    if not isinstance(prompt, str):
        raise ObservationError(f"'prompt' must be a str (the instruction), got {_describe(prompt)}")
    if len(prompt) > config.max_prompt_chars:
        raise ObservationError(f"'prompt' has {len(prompt)} characters; at most {config.max_prompt_chars}")

    state = _parse_state(msg["state"], spec) if "state" in msg else None
    if spec.use_state and state is None:
        raise ObservationError(
            "missing key 'state': this policy uses proprioception, send 'state' (Ds,) every step"
        )
    return Observation(images=np.stack(views), prompt=prompt, state=state, reset=reset, infer=infer)


class History:
    """The last To observed frames of one connection (one episode at a time)."""

    def __init__(self, n_obs_steps: int) -> None:
        self.n_obs_steps = n_obs_steps
        self.frames: collections.deque[tuple[np.ndarray, np.ndarray | None]] = collections.deque(
            maxlen=n_obs_steps
        )

    def clear(self) -> None:
        self.frames.clear()

    def append(self, images: np.ndarray, state: np.ndarray | None) -> None:
        if self.frames:
            prev_state = self.frames[-1][1]
            if (prev_state is None) != (state is None) or (
                state is not None and prev_state is not None and prev_state.shape != state.shape
            ):
                raise ObservationError(
                    f"'state' changed within an episode (was {_describe(prev_state)}, now {_describe(state)}); "
                    f"send the same state layout every step or start a new episode with 'reset': True"
                )
        self.frames.append((images, state))

    def window(self) -> tuple[np.ndarray, np.ndarray | None, int]:
        """(To, V, h, w, 3) images, (To, Ds) state or None, and how many leading slots are padding."""
        frames = list(self.frames)
        n_pad = self.n_obs_steps - len(frames)
        frames = [frames[0]] * n_pad + frames  # pad before with the first observation
        images = np.stack([f[0] for f in frames])  # (To, V, h, w, 3)
        state = None if frames[-1][1] is None else np.stack([f[1] for f in frames])  # (To, Ds)
        return images, state, n_pad


def observation_batch(
    images: np.ndarray, state: np.ndarray | None, n_pad: int, prompt: str, use_state: bool
) -> dict:
    """The policy's observation batch (B = 1) from one connection's window (as closed-loop eval builds it)."""
    import torch

    from robot_dift.constants import OBS_IMAGES, OBS_IS_PAD, OBS_STATE, TASK

    to = images.shape[0]
    batch: dict[str, Any] = {
        OBS_IMAGES: torch.from_numpy(images).permute(0, 1, 4, 2, 3).contiguous()[None],  # (1, To, V, 3, h, w)
        TASK: [prompt],
        OBS_IS_PAD: (torch.arange(to) < n_pad)[None],  # (1, To) bool, True for the repeated first frame
    }
    if use_state:
        batch[OBS_STATE] = torch.from_numpy(state)[None]  # (1, To, Ds)
    return batch


def _error_frame(message: str) -> str:
    return json.dumps({"error": message})


class PolicyServer:
    """Serves one `VisuomotorPolicy` to any number of websocket connections, one forward at a time."""

    def __init__(self, policy: Any, config: ServerConfig | None = None) -> None:
        self.policy = policy
        self.config = config or ServerConfig()
        self.spec = PolicySpec.from_policy(policy)
        self.metadata = policy_metadata(self.spec, self.config)
        self._metadata_frame = wire.packb(self.metadata)
        self._lock = asyncio.Lock()  # created lazily-bound to the running loop on first use (3.10+)
        self._served_session: object | None = None  # the connection whose episode the policy last saw
        self.stats = collections.Counter()  # connections, requests, inferences, errors

    # -- HTTP ------------------------------------------------------------------------------------
    def process_request(self, connection: ServerConnection, request: Any) -> Any:
        if request.path.split("?", 1)[0] == HEALTH_PATH:
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        return None

    # -- websocket -------------------------------------------------------------------------------
    async def handler(self, ws: ServerConnection) -> None:
        self.stats["connections"] += 1
        session = _Session(self.spec.n_obs_steps)
        peer = ws.remote_address
        logger.info("connection from %s", peer)
        try:
            await ws.send(self._metadata_frame)
            prev_total_ms: float | None = None
            async for message in ws:
                t0 = time.perf_counter()
                reply = await self._respond(session, message, t0, prev_total_ms)
                await ws.send(reply)
                prev_total_ms = (time.perf_counter() - t0) * 1000
        except websockets.ConnectionClosed as closed:
            logger.info("connection from %s closed (%s)", peer, closed)
        finally:
            if self._served_session is session:
                self._served_session = None

    async def _respond(self, session: _Session, message: Any, t0: float, prev_total_ms: float | None) -> Any:
        self.stats["requests"] += 1
        try:
            return await self._serve_one(session, message, t0, prev_total_ms)
        except (ObservationError, wire.WireError) as err:
            self.stats["errors"] += 1
            logger.debug("bad request: %s", err)
            return _error_frame(str(err))
        except Exception as err:  # a fault inside the policy: report it, keep serving
            self.stats["errors"] += 1
            logger.exception("policy failed on a request")
            return _error_frame(f"policy raised {type(err).__name__}: {err}")

    async def _serve_one(
        self, session: _Session, message: Any, t0: float, prev_total_ms: float | None
    ) -> Any:
        if isinstance(message, str):
            raise ObservationError("expected a binary msgpack frame, got a text frame")
        if len(message) > self.config.max_message_bytes:
            raise ObservationError(
                f"request of {len(message)} bytes exceeds the server's max_message_bytes="
                f"{self.config.max_message_bytes}; send images at {self.spec.image_size}x{self.spec.image_size}"
            )
        obs = parse_observation(wire.unpackb(message), self.spec, self.config)
        if obs.reset:
            session.history.clear()
            session.new_episode = True
        if obs.images is None:
            return wire.packb({"reset": True})
        session.history.append(obs.images, obs.state)
        decode_ms = (time.perf_counter() - t0) * 1000
        timing: dict[str, float] = {"decode_ms": decode_ms}
        if prev_total_ms is not None:
            timing["prev_total_ms"] = prev_total_ms
        if not obs.infer:
            timing["total_ms"] = (time.perf_counter() - t0) * 1000
            return wire.packb(
                {"observed": True, "history": len(session.history.frames), "server_timing": timing}
            )

        images, state, n_pad = session.history.window()
        batch = observation_batch(images, state, n_pad, obs.prompt, self.spec.use_state)
        t_wait = time.perf_counter()
        async with self._lock:
            t_start = time.perf_counter()
            must_reset = session.new_episode or self._served_session is not session
            if session.new_episode and self.config.seed is not None:
                session.generator = self._new_generator()
            self._served_session = session
            session.new_episode = False
            trajectory = await asyncio.to_thread(self._predict, batch, must_reset, session.generator)
            t_end = time.perf_counter()
        self.stats["inferences"] += 1
        actions = self._check_trajectory(trajectory)[self.spec.actions_start_index :]  # (H - To + 1, Da)
        timing.update(
            queue_ms=(t_start - t_wait) * 1000,
            infer_ms=(t_end - t_start) * 1000,
            total_ms=(time.perf_counter() - t0) * 1000,
        )
        return wire.packb({"actions": actions, "server_timing": timing})

    def _predict(self, batch: dict, must_reset: bool, generator: Any) -> Any:
        import torch

        with torch.inference_mode():
            if must_reset:
                self.policy.reset()
            return self.policy.predict_trajectory(batch, generator=generator)

    def _new_generator(self) -> Any:
        """A generator on the policy's device seeded with `config.seed` (one per episode)."""
        import torch

        device = getattr(self.policy, "device", None)
        if device is None and isinstance(self.policy, torch.nn.Module):
            device = next((t.device for t in (*self.policy.parameters(), *self.policy.buffers())), None)
        return torch.Generator(device=device or "cpu").manual_seed(self.config.seed)

    def _check_trajectory(self, trajectory: Any) -> np.ndarray:
        want = (1, self.spec.horizon, self.spec.action_dim)
        if tuple(getattr(trajectory, "shape", ())) != want:
            raise RuntimeError(
                f"policy returned {_describe(trajectory)} of shape {tuple(getattr(trajectory, 'shape', ()))}; "
                f"predict_trajectory must give (B, H, Da) = {want}"
            )
        actions = (
            trajectory.detach().float().cpu().numpy()[0] if hasattr(trajectory, "detach") else trajectory[0]
        )
        actions = np.asarray(actions, dtype=np.float32)  # (H, Da)
        if not np.isfinite(actions).all():
            raise RuntimeError(
                "policy produced non-finite actions (NaN or inf); refusing to send them to a robot"
            )
        return actions

    # -- lifecycle -------------------------------------------------------------------------------
    def _serve(self, host: str, port: int) -> Any:
        c = self.config
        return serve(
            self.handler,
            host,
            port,
            process_request=self.process_request,
            max_size=c.hard_max_message_bytes,
            max_queue=4,  # request/reply: a client has one message in flight; bounds buffered bytes
            compression=None,
            ping_interval=c.ping_interval_s,
            ping_timeout=c.ping_timeout_s,
        )

    async def run(
        self, host: str, port: int, stop: asyncio.Future | None = None, on_ready: Any | None = None
    ) -> None:
        """Serve until `stop` resolves (forever if None). `on_ready(port)` is called once listening."""
        async with self._serve(host, port) as server:
            bound = _bound_port(server)
            logger.info("serving %s (%s) on ws://%s:%d", self.spec.name, PROTOCOL, host, bound)
            if on_ready is not None:
                on_ready(bound)
            await (stop if stop is not None else asyncio.get_running_loop().create_future())


class _Session:
    def __init__(self, n_obs_steps: int) -> None:
        self.history = History(n_obs_steps)
        self.new_episode = True
        self.generator: Any = None  # per-episode sampling noise when ServerConfig.seed is set


def _bound_port(server: Server) -> int:
    return int(next(iter(server.sockets)).getsockname()[1])


def serve_policy(
    policy: Any, host: str = "127.0.0.1", port: int = 8000, config: ServerConfig | None = None
) -> None:
    """Serve `policy` on ws://host:port until SIGINT / SIGTERM (blocking)."""
    server = PolicyServer(policy, config)

    async def main() -> None:
        loop = asyncio.get_running_loop()
        stop = loop.create_future()
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(NotImplementedError, RuntimeError):
                loop.add_signal_handler(sig, lambda: stop.done() or stop.set_result(None))
        await server.run(
            host, port, stop, on_ready=lambda p: print(f"serving on ws://{host}:{p}", flush=True)
        )

    asyncio.run(main())


@dataclass
class BackgroundServer:
    """A server running in a thread of this process (tests, benchmarks, examples)."""

    server: PolicyServer
    host: str
    port: int
    _loop: asyncio.AbstractEventLoop = dataclasses.field(repr=False)
    _stop: asyncio.Future = dataclasses.field(repr=False)
    _thread: threading.Thread = dataclasses.field(repr=False)

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def stop(self) -> None:
        if self._thread.is_alive():
            self._loop.call_soon_threadsafe(lambda: self._stop.done() or self._stop.set_result(None))
            self._thread.join(timeout=10)


@contextlib.contextmanager
def serve_in_background(
    policy: Any, host: str = "127.0.0.1", port: int = 0, config: ServerConfig | None = None
) -> Iterator[BackgroundServer]:
    """Run a `PolicyServer` in a daemon thread; port 0 picks a free port (see `.port`)."""
    server = PolicyServer(policy, config)
    ready = threading.Event()
    state: dict[str, Any] = {}

    def thread_main() -> None:
        loop = asyncio.new_event_loop()
        state["loop"] = loop
        state["stop"] = loop.create_future()
        try:
            loop.run_until_complete(
                server.run(host, port, state["stop"], on_ready=lambda p: (state.update(port=p), ready.set()))
            )
        except BaseException as err:  # surfaced to the caller below
            state["error"] = err
            ready.set()
        finally:
            loop.close()

    thread = threading.Thread(target=thread_main, name="robot-dift-policy-server", daemon=True)
    thread.start()
    if not ready.wait(timeout=30) or "error" in state:
        raise RuntimeError(
            f"policy server failed to start on {host}:{port}: {state.get('error', 'timeout')!r}"
        )
    handle = BackgroundServer(server, host, state["port"], state["loop"], state["stop"], thread)
    try:
        yield handle
    finally:
        handle.stop()


# -- command line ---------------------------------------------------------------------------------
def _run_cli(args: argparse.Namespace) -> int:
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO, format="%(asctime)s %(levelname)s %(message)s"
    )
    if not args.verbose:  # websockets logs every connection and /healthz probe at INFO
        logging.getLogger("websockets").setLevel(logging.WARNING)
    dummy_options = {
        "--dummy-cameras": args.dummy_cameras,
        "--dummy-image-size": args.dummy_image_size,
        "--dummy-compute-ms": args.dummy_compute_ms,
    }
    if args.dummy_policy:
        from robot_dift.serve.dummy import DummyPolicy, DummyPolicyConfig

        policy = DummyPolicy(
            DummyPolicyConfig(
                camera_names=tuple((args.dummy_cameras or "corner,gripperPOV").split(",")),
                image_size=args.dummy_image_size or 64,
                compute_ms=args.dummy_compute_ms or 0.0,
            )
        )
    else:
        given = [name for name, value in dummy_options.items() if value is not None]
        if given:
            raise SystemExit(f"robot-dift serve: {', '.join(given)} only apply with --dummy-policy")
        from robot_dift.policy import load_policy  # lazy: the policy stack pulls torch/diffusers

        policy = load_policy(args.policy)
    config = ServerConfig(
        max_message_bytes=int(args.max_message_mb * 2**20),
        hard_max_message_bytes=int(max(args.max_message_mb * 4, 64) * 2**20),
        seed=args.seed,
    )
    serve_policy(policy, args.host, args.port, config)
    return 0


def _positive_float(text: str) -> float:
    value = float(text)
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text!r}")
    return value


def register_cli(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "serve",
        help="websocket policy server (openpi wire convention)",
        description=__doc__.split("\n\n", 1)[0]
        + "\n\nSee robot_dift/serve/server.py for the request and reply layout; clients: "
        "robot_dift.serve.client.PolicyClient or openpi_client.WebsocketClientPolicy.",
    )
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument(
        "--policy", metavar="DIR", help="checkpoint directory, loaded with robot_dift.policy.load_policy"
    )
    source.add_argument(
        "--dummy-policy",
        action="store_true",
        help="serve the deterministic test policy (robot_dift.serve.dummy) instead of a checkpoint, "
        "to check robot-side wiring; its actions are NOT a controller",
    )
    p.add_argument(
        "--host",
        default="127.0.0.1",
        help="address to listen on (default 127.0.0.1, this machine only; the server has no authentication, "
        "so listen on other interfaces only inside a trusted network)",
    )
    p.add_argument(
        "--port", type=int, default=8000, help="TCP port (default 8000, openpi's default; 0 = any free)"
    )
    p.add_argument(
        "--max-message-mb",
        type=_positive_float,
        default=16.0,
        help="requests larger than this get an error reply (default 16 MiB); frames over max(4x this, 64 MiB) "
        "close the connection",
    )
    p.add_argument(
        "--dummy-cameras",
        default=None,
        help="--dummy-policy camera names, comma-separated (default corner,gripperPOV)",
    )
    p.add_argument(
        "--dummy-image-size", type=int, default=None, help="--dummy-policy square image side (default 64)"
    )
    p.add_argument(
        "--dummy-compute-ms",
        type=float,
        default=None,
        help="--dummy-policy added cost per call, ms (default 0)",
    )
    p.add_argument(
        "--seed",
        type=int,
        default=None,
        help="seed the policy's sampling noise at every episode start (reproducible replies); "
        "default: torch's global RNG",
    )
    p.add_argument("-v", "--verbose", action="store_true", help="log every rejected request")
    p.set_defaults(func=_run_cli)
