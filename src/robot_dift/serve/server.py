"""Websocket policy server in the openpi convention: `robot-dift serve --policy DIR --port 8000`.

Protocol (one connection = one robot; every message is msgpack-numpy, see `robot_dift.serve.wire`;
docs/serving.md has the whole protocol, every limit and how to drive it with openpi-client):

1. On connect the server sends the metadata map (`policy_metadata`): policy_name, camera_names,
   image_size, image_shape [h, w, 3], n_obs_steps (To), horizon (H), n_action_steps (Ta),
   action_dim, use_state, state_dim (or None), actions_start_index (To - 1), actions_length
   (H - To + 1), request_keys, max_message_bytes, stateless, reset_after_idle_s, limits, protocol.
2. Each request is one observation of the *current* control step:
       {"images": {camera_name: (h, w, 3) uint8 RGB, ... one per metadata camera_names},
        "prompt": str,                      # the language instruction (may be "")
        "state": (Ds,) float,               # optional; required when use_state
        "reset": bool,                      # optional; True = first frame of a new episode
        "infer": bool}                      # optional, default True; False = only record the frame
   The server keeps the last To frames per connection (`robot_dift.serve.episodes.Session`, an
   `ObservationHistory`, the class closed-loop evaluation uses). At an episode start the history
   holds one frame, which is repeated to fill To slots (OBS_IS_PAD marks them). An episode starts
   at the connection's first frame, at "reset": True, and with `--reset-after-idle S` after an idle
   gap of more than S seconds; a frame that looks like a new episode without one of these (a long
   idle gap, a changed prompt) draws a one-time "warning" in the reply and the log.
   Stateless mode (`--stateless`, as openpi's own servers are): the server keeps nothing between
   requests; each camera sends a (K, h, w, 3) stack of its last K <= To frames, oldest first (an
   (h, w, 3) image is K = 1, an episode's first frame), "state" (K, Ds) or (Ds,) for K = 1, and
   every request is planned as an episode start (with `--seed`: the same noise every request).
3. The reply to an inference request is
       {"actions": (H - To + 1, action_dim) float32,
        "server_timing": {"decode_ms", "queue_ms", "infer_ms", "batch_size", "total_ms", "prev_total_ms"?},
        "episode_start": "connection" | "reset" | "idle" (only when this frame started an episode),
        "warning": str (at most once per connection)}
   `actions[0]` is the action for the current step: the policy predicts H actions for indices
   0..H-1 of its window, whose index To-1 is the newest observation, and the server returns
   indices To-1..H-1. An action-chunk broker executes the first Ta (8) and then re-plans.
   A request with "infer": False gets {"observed": True, "history": n, "server_timing": {...}};
   {"reset": True} alone gets {"reset": True}.
4. Any bad request gets an error reply and the connection keeps serving. The error reply is a
   *text* frame holding JSON {"error": "<what is wrong>"}, at most `max_error_bytes` (2 KiB)
   whatever the request: openpi-client's WebsocketClientPolicy raises RuntimeError on a text frame,
   so its users see the message. Messages above `max_message_bytes` get such an error, and so do
   messages over the structural limits (`robot_dift.serve.wire.WireLimits`, checked before
   msgpack builds anything); above `hard_max_message_bytes` the websocket layer closes that
   connection with code 1009 (the frame is refused from its header, never buffered).

Access (checked in the websocket handshake, before any message; `/healthz` stays open):
with `--api-key KEY` / `--api-key-file PATH` a connection must send openpi-client's header
`Authorization: Api-Key <key>` (what `WebsocketClientPolicy(api_key=...)` and
`PolicyClient(api_key=...)` send); a wrong or missing key gets HTTP 401 and nothing more (the
comparison is constant-time). `--max-connections N` (default 64): a connection beyond N open
ones gets HTTP 503 with a one-line reason; connections already open are unaffected. Listening
beyond loopback without a key logs a warning at start-up.

Concurrency: the event loop only moves bytes. Each message is decoded and validated in a decode
thread (bounded by the structural limits to ~1 ms of GIL time, so no message stalls other
connections; docs/serving.md has the measurements behind a thread rather than a process), and
the policy runs in one policy thread (`robot_dift.serve.batching.PlanBatcher`) that gathers the
requests arriving while a forward runs into one batched forward (`--max-batch`,
`--batch-wait-ms`). Every row keeps its connection's history and generator, so batching does not
change a robot's actions. A request whose client disconnects while it waits is dropped before
its forward (its row never reaches the policy). The server holds all per-episode state itself
(history, frame embeddings, generator); the policy's `reset()` is never needed between robots.
"""

from __future__ import annotations

import asyncio
import collections
import concurrent.futures
import contextlib
import dataclasses
import hashlib
import hmac
import http
import ipaddress
import logging
import math
import signal
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import websockets
from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.protocol import State

from robot_dift.constants import SERVE_PREFERS
from robot_dift.policy.inference import prepare_for_inference
from robot_dift.serve import wire
from robot_dift.serve.batching import PlanBatcher
from robot_dift.serve.episodes import EpisodeRules, Session, append_frames, new_history
from robot_dift.serve.protocol import (  # noqa: F401  (re-exported: the protocol's public names)
    PROTOCOL,
    REQUEST_KEYS,
    Observation,
    ObservationError,
    PolicySpec,
    error_frame,
    parse_observation,
)

logger = logging.getLogger(__name__)

HEALTH_PATH = "/healthz"
API_KEY_SCHEME = "Api-Key"  # openpi-client: {"Authorization": f"Api-Key {api_key}"}
MAX_API_KEY_CHARS = 4096


def check_api_key(key: str) -> str:
    """`key` if it can travel in an HTTP header as openpi sends it, else ValueError naming the problem."""
    if not isinstance(key, str) or not key:
        raise ValueError("the API key is empty; give a key of printable ASCII characters without spaces")
    if len(key) > MAX_API_KEY_CHARS:
        raise ValueError(f"the API key has {len(key)} characters; at most {MAX_API_KEY_CHARS} are allowed")
    bad = sorted({c for c in key if not ("!" <= c <= "~")})
    if bad:
        raise ValueError(
            f"the API key holds {len(bad)} character(s) outside printable ASCII or whitespace "
            f"(e.g. {bad[0]!r}); an HTTP header carries printable ASCII without spaces"
        )
    return key


def read_api_key_file(path: str) -> str:
    """The key in `path` (surrounding whitespace and the trailing newline dropped)."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as err:
        raise ValueError(f"cannot read the API key file {path}: {err.strerror or err}") from None
    except UnicodeDecodeError:
        raise ValueError(f"the API key file {path} is not UTF-8 text") from None
    try:
        return check_api_key(text.strip())
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from None


def _digest(text: str) -> bytes:
    return hashlib.sha256(text.encode("utf-8", errors="surrogateescape")).digest()


@dataclass(frozen=True)
class ServerConfig:
    max_message_bytes: int = 16 * 2**20  # larger requests get an error reply
    hard_max_message_bytes: int = 64 * 2**20  # larger frames close the connection (code 1009)
    limits: wire.WireLimits | None = (
        None  # structural limits; None = WireLimits(max_bin_len=max_message_bytes)
    )
    max_prompt_chars: int = 4096
    max_error_bytes: int = 2048  # every error reply, JSON included, fits in this many bytes
    ping_interval_s: float | None = 20.0  # websocket keep-alive; None disables
    ping_timeout_s: float | None = 60.0  # a CPU forward at paper scale takes seconds
    seed: int | None = None  # seeds the sampling noise per episode: same observations -> same actions
    max_batch: int = 8  # rows in one batched forward; 1 = one request per forward
    batch_wait_ms: float = 5.0  # an idle policy waits this long for more rows when others could come
    stateless: bool = False  # each request carries its frames (K <= To stacks); nothing kept between requests
    reset_after_idle_s: float | None = None  # an idle gap longer than this starts a new episode
    warn_idle_s: float | None = 5.0  # an idle gap longer than this without a reset draws the warning
    decode_threads: int = 2
    # a connection must send "Authorization: Api-Key <api_key>"; None: no check (loopback use)
    api_key: str | None = dataclasses.field(default=None, repr=False)
    max_connections: int | None = 64  # open websocket connections; None = no cap

    def __post_init__(self) -> None:
        if self.api_key is not None:
            check_api_key(self.api_key)
        if self.max_connections is not None and (
            not isinstance(self.max_connections, int) or self.max_connections < 1
        ):
            raise ValueError(f"max_connections must be an int >= 1 or None, got {self.max_connections=}")
        if self.max_message_bytes < 1024:
            raise ValueError(f"max_message_bytes must be >= 1024, got {self.max_message_bytes=}")
        if self.hard_max_message_bytes < self.max_message_bytes:
            raise ValueError(
                f"hard_max_message_bytes must be >= max_message_bytes, got "
                f"{self.hard_max_message_bytes=}, {self.max_message_bytes=}"
            )
        if self.max_prompt_chars < 0:
            raise ValueError(f"max_prompt_chars must be >= 0, got {self.max_prompt_chars=}")
        if self.max_error_bytes < 256:
            raise ValueError(f"max_error_bytes must be >= 256, got {self.max_error_bytes=}")
        if self.seed is not None and self.seed < 0:
            raise ValueError(f"seed must be >= 0 or None, got {self.seed=}")
        if self.max_batch < 1 or self.decode_threads < 1:
            raise ValueError(
                f"max_batch and decode_threads must be >= 1, got {self.max_batch=}, {self.decode_threads=}"
            )
        if not (math.isfinite(self.batch_wait_ms) and self.batch_wait_ms >= 0):
            raise ValueError(f"batch_wait_ms must be >= 0, got {self.batch_wait_ms=}")
        for name in ("ping_interval_s", "ping_timeout_s", "reset_after_idle_s", "warn_idle_s"):
            value = getattr(self, name)
            if value is not None and not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be > 0 or None, got {value!r}")
        if self.stateless and self.reset_after_idle_s is not None:
            raise ValueError("reset_after_idle_s has no effect on a stateless server (it keeps no episodes)")

    @property
    def wire_limits(self) -> wire.WireLimits:
        return self.limits or wire.WireLimits(max_bin_len=self.max_message_bytes)


def policy_metadata(spec: PolicySpec, config: ServerConfig) -> dict[str, Any]:
    """The map sent on connect (openpi: `get_server_metadata()` on the client)."""
    limits = config.wire_limits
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
        "stateless": config.stateless,
        "max_frames_per_request": spec.n_obs_steps if config.stateless else 1,
        "reset_after_idle_s": config.reset_after_idle_s,
        "limits": {**dataclasses.asdict(limits), "max_error_bytes": config.max_error_bytes},
    }


class PolicyServer:
    """Serves one `VisuomotorPolicy` to any number of websocket connections (one robot each)."""

    def __init__(self, policy: Any, config: ServerConfig | None = None) -> None:
        self.policy = policy
        self.config = config or ServerConfig()
        self.spec = PolicySpec.from_policy(policy)
        self.metadata = policy_metadata(self.spec, self.config)
        self._metadata_frame = wire.packb(self.metadata)
        self._limits = self.config.wire_limits
        self._rules = EpisodeRules(self.config.reset_after_idle_s, self.config.warn_idle_s)
        self._max_frames = self.spec.n_obs_steps if self.config.stateless else 1
        self._device = _policy_device(policy)
        self.batcher: PlanBatcher | None = None  # created by run(), on the serving loop
        self._decoder: concurrent.futures.ThreadPoolExecutor | None = None
        self.open_connections = 0
        self._admitted: set[ServerConnection] = set()  # handshakes accepted and not yet closed
        self._expected_auth = (
            None if self.config.api_key is None else _digest(f"{API_KEY_SCHEME} {self.config.api_key}")
        )
        # connections, requests, inferences (rows planned), forwards (policy calls), errors, warnings,
        # episodes, idle_resets, dropped (requests whose client left before the reply; the batcher's
        # rows_dropped counts those of them whose row it never computed),
        # refused_auth (HTTP 401), refused_full (HTTP 503)
        self.stats = collections.Counter()

    # -- HTTP ------------------------------------------------------------------------------------
    def process_request(self, connection: ServerConnection, request: Any) -> Any:
        """The handshake's checks, in order: /healthz (open), the API key (401), the cap (503)."""
        if request.path.split("?", 1)[0] == HEALTH_PATH:
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        if self._expected_auth is not None and not self._authorized(request.headers):
            self.stats["refused_auth"] += 1
            logger.warning("refused %s: wrong or missing API key (HTTP 401)", connection.remote_address)
            return connection.respond(http.HTTPStatus.UNAUTHORIZED, "Unauthorized\n")
        cap = self.config.max_connections
        if cap is not None:
            # handshakes accepted earlier whose connection is not closed yet, handled or about to be
            self._admitted = {c for c in self._admitted if c.protocol.state is not State.CLOSED}
            if len(self._admitted) >= cap:
                self.stats["refused_full"] += 1
                logger.warning(
                    "refused %s: %d connections open, the limit (HTTP 503)", connection.remote_address, cap
                )
                return connection.respond(
                    http.HTTPStatus.SERVICE_UNAVAILABLE,
                    f"the server holds its limit of {cap} connections (--max-connections); retry later\n",
                )
            self._admitted.add(connection)
        return None

    def _authorized(self, headers: Any) -> bool:
        values = headers.get_all("Authorization")
        if len(values) != 1:
            return False
        # constant time: compare fixed-length digests, so neither the key nor its length leaks
        return hmac.compare_digest(_digest(values[0].strip()), self._expected_auth)

    # -- websocket -------------------------------------------------------------------------------
    async def handler(self, ws: ServerConnection) -> None:
        self.stats["connections"] += 1
        self.open_connections += 1
        peer = ws.remote_address
        session = Session(self.spec, self._new_generator, self._rules, peer)
        logger.info("connection from %s", peer)
        closed = asyncio.ensure_future(ws.wait_closed())  # resolves when the client goes, even mid-request
        try:
            await ws.send(self._metadata_frame)
            prev_total_ms: float | None = None
            async for message in ws:
                t0 = time.perf_counter()
                respond = asyncio.ensure_future(self._respond(session, message, t0, prev_total_ms))
                await asyncio.wait((respond, closed), return_when=asyncio.FIRST_COMPLETED)
                if not respond.done():
                    # The client left while its request waited (decode, batch queue): cancelling the
                    # waiter cancels its row, which the batcher then drops before the forward.
                    respond.cancel()
                    await asyncio.wait((respond,))
                    self.stats["dropped"] += 1
                    logger.info("connection from %s closed with a request in flight; dropped it", peer)
                    break
                await ws.send(respond.result())
                session.last_reply = time.monotonic()
                prev_total_ms = (time.perf_counter() - t0) * 1000
        except websockets.ConnectionClosed as closed_error:
            logger.info("connection from %s closed (%s)", peer, closed_error)
        finally:
            closed.cancel()
            self._admitted.discard(ws)
            self.open_connections -= 1

    async def _respond(self, session: Session, message: Any, t0: float, prev_total_ms: float | None) -> Any:
        self.stats["requests"] += 1
        bound = self.config.max_error_bytes
        try:
            return await self._serve_one(session, message, t0, prev_total_ms)
        except (ObservationError, wire.WireError) as err:
            self.stats["errors"] += 1
            logger.debug("bad request: %s", wire.cut(str(err), 300))
            return error_frame(str(err), bound)
        except Exception as err:  # a fault inside the policy: report it, keep serving
            self.stats["errors"] += 1
            logger.exception("policy failed on a request")
            return error_frame(f"policy raised {type(err).__name__}: {err}", bound)

    def _decode(self, message: bytes) -> Observation:
        """In a decode thread: structural limits, msgpack-numpy, then the request's checks."""
        obs = wire.unpackb(message, self._limits)
        return parse_observation(obs, self.spec, self.config.max_prompt_chars, self._max_frames)

    async def _serve_one(self, session: Session, message: Any, t0: float, prev_total_ms: float | None) -> Any:
        arrived = time.monotonic()
        if isinstance(message, str):
            raise ObservationError("expected a binary msgpack frame, got a text frame")
        if len(message) > self.config.max_message_bytes:
            raise ObservationError(
                f"request of {len(message)} bytes exceeds the server's max_message_bytes="
                f"{self.config.max_message_bytes}; send images at {self.spec.image_size}x{self.spec.image_size}"
            )
        assert self._decoder is not None, "PolicyServer.run() is not running"
        obs = await asyncio.get_running_loop().run_in_executor(self._decoder, self._decode, message)
        if obs.frames is None:  # {"reset": True} alone
            session.reset()
            return wire.packb({"reset": True})
        timing: dict[str, float] = {"decode_ms": (time.perf_counter() - t0) * 1000}
        if prev_total_ms is not None:
            timing["prev_total_ms"] = prev_total_ms
        reply: dict[str, Any] = {}
        if self.config.stateless:  # the request's own frames are the whole history
            history, generator, started, warning = new_history(self.spec), self._new_generator(), None, None
            append_frames(history, obs)
        else:
            started, warning = session.observe(obs, arrived)
            history, generator = session.history, session.generator
            self.stats["episodes"] += started is not None
            self.stats["idle_resets"] += started == "idle"
            self.stats["warnings"] += warning is not None
        if started is not None:
            reply["episode_start"] = started
        if warning is not None:
            reply["warning"] = warning
        if not obs.infer:
            timing["total_ms"] = (time.perf_counter() - t0) * 1000
            return wire.packb({"observed": True, "history": len(history), "server_timing": timing, **reply})

        assert self.batcher is not None
        result = await self.batcher.plan(history, obs.prompt, generator)
        self.stats["inferences"] += 1
        self.stats["forwards"] = self.batcher.forwards
        timing.update(
            queue_ms=result.queue_ms,
            infer_ms=result.infer_ms,
            batch_size=result.batch_size,
            total_ms=(time.perf_counter() - t0) * 1000,
        )
        actions = result.trajectory[self.spec.actions_start_index :]  # (H - To + 1, Da)
        return wire.packb({"actions": actions, "server_timing": timing, **reply})

    def _new_generator(self) -> Any:
        """A generator on the policy's device: seeded with `config.seed`, else from fresh entropy.

        One per episode (per request when stateless): each row of a batched forward draws its noise
        from its own generator, so batching never couples two robots' actions."""
        import torch  # lazy: heavy dependency (torch)

        generator = torch.Generator(device=self._device)
        if self.config.seed is None:
            generator.seed()
        else:
            generator.manual_seed(self.config.seed)
        return generator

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
        c = self.config
        self.batcher = PlanBatcher(
            self.policy,
            self.spec.horizon,
            self.spec.action_dim,
            c.max_batch,
            c.batch_wait_ms,
            expected=lambda: self.open_connections,
        )
        self._decoder = concurrent.futures.ThreadPoolExecutor(
            c.decode_threads, thread_name_prefix="robot-dift-decode"
        )
        batching = asyncio.create_task(self.batcher.run(), name="robot-dift-batcher")
        try:
            async with self._serve(host, port) as server:
                bound = _bound_port(server)
                if c.api_key is None and not _loopback_only(server):
                    logger.warning(
                        "listening on %s:%d beyond loopback WITHOUT an API key: anyone who can reach this "
                        "port can drive the robot. Set --api-key-file PATH (or --api-key KEY), or listen "
                        "on 127.0.0.1",
                        host,
                        bound,
                    )
                logger.info(
                    "serving %s (%s) on ws://%s:%d, max_batch=%d, %s, %s, max_connections=%s",
                    self.spec.name,
                    PROTOCOL,
                    host,
                    bound,
                    c.max_batch,
                    "stateless" if c.stateless else "history kept per connection",
                    "API key required" if c.api_key is not None else "no API key",
                    c.max_connections,
                )
                if on_ready is not None:
                    on_ready(bound)
                await (stop if stop is not None else asyncio.get_running_loop().create_future())
        finally:
            batching.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await batching
            self._decoder.shutdown(wait=False, cancel_futures=True)


def _policy_device(policy: Any) -> Any:
    import torch  # lazy: heavy dependency (torch)

    device = getattr(policy, "device", None)
    if device is None and isinstance(policy, torch.nn.Module):
        device = next((t.device for t in (*policy.parameters(), *policy.buffers())), None)
    return device or "cpu"


def _bound_port(server: Server) -> int:
    return int(next(iter(server.sockets)).getsockname()[1])


def _loopback_only(server: Server) -> bool:
    """True when every socket listens on a loopback address (127.0.0.0/8, ::1)."""
    for sock in server.sockets:
        address = sock.getsockname()
        try:
            if not ipaddress.ip_address(address[0].split("%", 1)[0]).is_loopback:
                return False
        except (ValueError, IndexError, TypeError):  # a Unix socket or an unknown family: not loopback
            return False
    return True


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


# -- the deployed path ---------------------------------------------------------------------------
def load_served_policy(
    path: str,
    dtype: str | None = "auto",
    device: str | None = None,
    runtime: str = "torch",
    threads: int | None = None,
) -> Any:
    """The deployed path. runtime "torch": load a saved policy folder and `prepare_for_inference` it
    once (cast to `dtype` once, SDPA attention, eval, no gradients); "onnx": an `export-onnx` folder
    run by ONNX Runtime (fp32, CPU). The server then plans with `plan_trajectories`, which embeds each
    frame of a connection's history once."""
    if runtime == "onnx":
        if dtype not in (None, "auto", "fp32") or device not in (None, "cpu"):
            raise ValueError("--runtime onnx runs fp32 on the CPU (ONNX Runtime); drop --dtype / --device")
        # lazy: keeps 'serve --help' free of transformers/diffusers
        from robot_dift.export.onnx_runtime import load_onnx_policy

        return load_onnx_policy(path, threads=threads)
    if runtime != "torch":
        raise ValueError(f"runtime={runtime!r}; allowed: 'torch', 'onnx'")
    from robot_dift.policy import load_policy  # lazy: the policy stack pulls torch/diffusers

    return prepare_for_inference(
        load_policy(path), dtype=dtype or "auto", device=device, prefer=SERVE_PREFERS
    )
