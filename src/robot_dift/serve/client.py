"""Robot-side client for the policy server, and an action-chunk broker.

    client = PolicyClient("127.0.0.1", 8000)        # receives the server metadata on connect
    client = PolicyClient("robot-pc", 8000, api_key=key)   # a server started with --api-key(-file)
    broker = ActionChunkBroker(client, action_horizon=8)
    broker.reset()                                    # at every episode start
    while not done:
        obs = {"images": {"corner": rgb_uint8_hwc, ...}, "prompt": instruction}
        action = broker.infer(obs)["actions"]         # (action_dim,) for this control step
        ...

`PolicyClient` mirrors openpi-client's `WebsocketClientPolicy` (same wire format, same
`infer(obs) -> dict` / `reset()` / `get_server_metadata()`), and also sends the server the
episode reset (openpi's reset() sends nothing). It depends only on numpy, msgpack and websockets.
With `api_key` it sends the header openpi-client 0.1.2 sends, `Authorization: Api-Key <key>`.
Connection failures raise `ConnectionError` (`PolicyServerRefusedError` when the server answered
the handshake with an HTTP error, e.g. 401 for a wrong key, 503 at its connection limit) and a
server that goes away mid-run raises `PolicyServerError`; each is one line saying what happened and
what to do, with no chained traceback.
"""

from __future__ import annotations

import collections
import inspect
import json
import time
from typing import Any

import numpy as np
import websockets
from websockets.sync.client import ClientConnection, connect

from robot_dift.serve import wire

# websockets >= 17.1 warns unless a long-lived connection opts into `legacy=True` (returns it directly)
_CONNECT_KWARGS = {"legacy": True} if "legacy" in inspect.signature(connect).parameters else {}


class PolicyServerError(RuntimeError):
    """The server refused a request or closed the connection; the text is the server's reason."""


class PolicyServerRefusedError(ConnectionError):
    """The server answered the websocket handshake with an HTTP error (`status`: 401, 503, ...)."""

    def __init__(self, message: str, status: int) -> None:
        super().__init__(message)
        self.status = status


def _refusal(uri: str, err: websockets.InvalidStatus) -> PolicyServerRefusedError:
    status = err.response.status_code
    body = (err.response.body or b"").decode("utf-8", errors="replace").strip().splitlines()
    said = f": {wire.cut(body[0], 200)}" if body else ""
    if status == 401:
        advice = (
            "the API key is wrong or missing; pass api_key= the key the server was started with "
            "(robot-dift serve --api-key / --api-key-file)"
        )
    elif status == 503:
        advice = "the server is full or shutting down; retry later, or raise its --max-connections"
    else:
        advice = "is this a robot-dift (openpi-style) policy server?"
    return PolicyServerRefusedError(
        f"the server at {uri} refused the connection (HTTP {status}{said}); {advice}", status
    )


class PolicyClient:
    """Synchronous websocket client: one connection, one request in flight at a time."""

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 8000,
        *,
        connect_timeout_s: float = 10.0,
        timeout_s: float | None = 120.0,
        wait_for_server_s: float = 0.0,
        api_key: str | None = None,
    ) -> None:
        """`host` is a host name or a full "ws://host:port" URI (then `port` is unused);
        `timeout_s` bounds each reply (None waits forever); `wait_for_server_s` retries the
        connection that long (e.g. while a server process is still loading its checkpoint);
        `api_key` is sent as openpi-client sends it (`Authorization: Api-Key <key>`)."""
        if wait_for_server_s < 0:
            raise ValueError(f"wait_for_server_s must be >= 0, got {wait_for_server_s=}")
        if api_key is not None and (not api_key or any(not ("!" <= c <= "~") for c in api_key)):
            raise ValueError("api_key must be a non-empty string of printable ASCII without spaces")
        self.uri = host if host.startswith(("ws://", "wss://")) else f"ws://{host}:{port}"
        self.timeout_s = timeout_s
        headers = {"Authorization": f"Api-Key {api_key}"} if api_key else None
        deadline = time.monotonic() + wait_for_server_s
        while True:
            try:
                self._ws: ClientConnection = connect(
                    self.uri,
                    compression=None,
                    max_size=None,
                    open_timeout=connect_timeout_s,
                    additional_headers=headers,
                    **_CONNECT_KWARGS,
                )
                break
            except websockets.InvalidStatus as err:  # the server is there and said no: retrying won't help
                raise _refusal(self.uri, err) from None
            except (OSError, websockets.InvalidHandshake, TimeoutError) as err:
                if time.monotonic() >= deadline:
                    raise ConnectionError(
                        f"no policy server at {self.uri} ({type(err).__name__}: {wire.cut(str(err), 160)}); "
                        f"start one with `robot-dift serve --policy DIR --port {self.uri.rsplit(':', 1)[-1]}`, "
                        f"or check the host and port"
                    ) from None
                time.sleep(0.2)
        self._metadata = self._decode(self._recv())

    # -- openpi-compatible surface ---------------------------------------------------------------
    def get_server_metadata(self) -> dict[str, Any]:
        return self._metadata

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        """Send one observation; returns {"actions": (H - To + 1, Da), "server_timing": {...}}."""
        return self._request(obs)

    def reset(self) -> None:
        """Start a new episode: the server clears this connection's observation history."""
        reply = self._request({"reset": True})
        if reply.get("reset") is not True:
            raise PolicyServerError(f"server did not acknowledge the reset: {reply!r}")

    def observe(self, obs: dict[str, Any]) -> dict[str, Any]:
        """Record a frame in the server's history without running the policy ("infer": False)."""
        return self._request({**obs, "infer": False})

    def close(self) -> None:
        self._ws.close()

    def __enter__(self) -> PolicyClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- internals -------------------------------------------------------------------------------
    def _recv(self) -> Any:
        try:
            return self._ws.recv(timeout=self.timeout_s)
        except TimeoutError:
            raise PolicyServerError(
                f"no reply from {self.uri} within {self.timeout_s} s; the server is overloaded or hung "
                f"(raise timeout_s for a slow policy)"
            ) from None
        except websockets.ConnectionClosed as closed:
            raise self._closed_error(closed) from None

    def _closed_error(self, closed: websockets.ConnectionClosed) -> PolicyServerError:
        rcvd = closed.rcvd
        reason = f"code {rcvd.code}: {rcvd.reason}" if rcvd is not None else "no close frame"
        reason = reason.rstrip(": ")
        return PolicyServerError(
            f"the server at {self.uri} closed the connection ({reason}); if it stopped, restart it "
            f"(robot-dift serve) and reconnect"
        )

    def _request(self, msg: dict[str, Any]) -> dict[str, Any]:
        try:
            self._ws.send(wire.packb(msg))
        except websockets.ConnectionClosed as closed:
            raise self._closed_error(closed) from None
        except OSError as err:
            raise PolicyServerError(
                f"sending to {self.uri} failed ({type(err).__name__}: {err}); reconnect when the server is back"
            ) from None
        return self._decode(self._recv())

    @staticmethod
    def _decode(frame: Any) -> dict[str, Any]:
        if isinstance(frame, str):  # the server's error replies are JSON text frames
            try:
                message = json.loads(frame)["error"]
            except (ValueError, KeyError, TypeError):
                message = frame
            raise PolicyServerError(message)
        reply = wire.unpackb(frame)
        if not isinstance(reply, dict):
            raise PolicyServerError(f"server sent a {type(reply).__name__}, expected a map")
        return reply


class ActionChunkBroker:
    """Plays a predicted action chunk out one control step at a time and re-plans every
    `action_horizon` steps (Diffusion Policy's Ta: execute 8 of the 16 predicted actions).

    Like openpi-client's ActionChunkBroker, `infer(obs)` is called every control step and returns
    the reply with `actions` sliced to this step's (Da,) action. Unlike it, when the server's
    policy looks at To > 1 frames, the policy sees consecutive frames rather than frames Ta steps
    apart: the To-1 observations just before each re-plan are sent as "infer": False frames, or,
    with a stateless server (metadata "stateless"), kept here and sent with the re-plan as
    (K, h, w, 3) stacks. The first request of every episode carries "reset": True.
    """

    def __init__(self, client: PolicyClient, action_horizon: int = 8) -> None:
        meta = client.get_server_metadata()
        chunk = int(meta["actions_length"])
        if not 1 <= action_horizon <= chunk:
            raise ValueError(
                f"action_horizon must be in 1..{chunk} (the server returns {chunk} actions per chunk), "
                f"got {action_horizon=}"
            )
        self.client = client
        self.action_horizon = action_horizon
        self.n_obs_steps = int(meta["n_obs_steps"])
        self.stateless = bool(meta.get("stateless", False))
        self._window: collections.deque[dict[str, Any]] = collections.deque(maxlen=self.n_obs_steps)
        self._chunk: dict[str, Any] | None = None
        self._step = 0  # index of the next action within the chunk
        self._pending_reset = True
        self.n_plans = 0  # inference requests made (for logging / tests)

    def reset(self) -> None:
        self.client.reset()
        self._window.clear()
        self._chunk = None
        self._step = 0
        self._pending_reset = False

    def _stacked(self) -> dict[str, Any]:
        """The newest observation with images (K, h, w, 3) and state (K, Ds) over the kept window."""
        frames = list(self._window)
        request = dict(frames[-1])
        request["images"] = {
            cam: np.stack([f["images"][cam] for f in frames]) for cam in frames[-1]["images"]
        }
        if "state" in request:
            request["state"] = np.stack([np.asarray(f["state"]) for f in frames])
        return request

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        """The action for this control step: {"actions": (Da,), "server_timing": {...}}."""
        if self.stateless:
            if self._pending_reset:
                self._window.clear()
            self._window.append(obs)
        if self._chunk is None:
            request = self._stacked() if self.stateless else obs
            if self._pending_reset:
                request = {**request, "reset": True}
            self._chunk = self.client.infer(request)
            self._pending_reset = False
            self._step = 0
            self.n_plans += 1
        elif not self.stateless and self.action_horizon - self._step <= self.n_obs_steps - 1:
            self.client.observe(obs)  # a history frame the next re-plan needs
        out = {k: (v[self._step] if isinstance(v, np.ndarray) else v) for k, v in self._chunk.items()}
        self._step += 1
        if self._step >= self.action_horizon:
            self._chunk = None
        return out
