"""Policy server over loopback: metadata, actions, history, validation, limits, /healthz."""

import json
import threading
import time
import urllib.request

import numpy as np
import pytest
import torch
from websockets.sync.client import connect

from robot_dift.constants import OBS_IMAGES, OBS_IS_PAD, OBS_STATE
from robot_dift.serve import wire
from robot_dift.serve.client import PolicyClient, PolicyServerError
from robot_dift.serve.dummy import DummyPolicy, DummyPolicyConfig, expected_dummy_actions
from robot_dift.serve.server import ServerConfig, serve_in_background

CAMS = ("corner", "gripperPOV")
SIZE = 32


def make_obs(value: int = 100, state=None, **extra) -> dict:
    obs = {
        "images": {c: np.full((SIZE, SIZE, 3), value, np.uint8) for c in CAMS},
        "prompt": "press the button",
    }
    if state is not None:
        obs["state"] = state
    return {**obs, **extra}


@pytest.fixture
def policy():
    return DummyPolicy(DummyPolicyConfig(camera_names=CAMS, image_size=SIZE, use_state=True, state_dim=3))


@pytest.fixture
def server(policy):
    config = ServerConfig(max_message_bytes=64 * 1024, hard_max_message_bytes=256 * 1024)
    with serve_in_background(policy, config=config) as srv:
        yield srv


@pytest.fixture
def raw_ws(server):
    with connect(server.url, compression=None, max_size=None) as ws:
        wire.unpackb(ws.recv(timeout=5))  # metadata
        yield ws


def raw_request(ws, payload):
    ws.send(payload)
    reply = ws.recv(timeout=5)
    return json.loads(reply) if isinstance(reply, str) else wire.unpackb(reply)


STATE = np.array([0.1, 0.2, 0.3], np.float32)


def test_metadata_on_connect(server):
    with PolicyClient(port=server.port) as client:
        meta = client.get_server_metadata()
    assert meta["camera_names"] == list(CAMS) and meta["image_shape"] == [SIZE, SIZE, 3]
    assert (meta["n_obs_steps"], meta["horizon"], meta["n_action_steps"], meta["action_dim"]) == (2, 16, 8, 4)
    assert meta["actions_start_index"] == 1 and meta["actions_length"] == 15
    assert meta["use_state"] is True and meta["state_dim"] == 3 and meta["policy_name"] == "dummy"


def test_actions_are_the_trajectory_from_the_current_step(server):
    with PolicyClient(port=server.port) as client:
        reply = client.infer(make_obs(value=100, state=STATE))
    want = expected_dummy_actions(server.server.policy.config, 100.0, float(STATE.mean()))[
        1:
    ]  # indices To-1..H-1
    assert reply["actions"].shape == (15, 4) and reply["actions"].dtype == np.float32
    np.testing.assert_allclose(reply["actions"], want.numpy(), atol=1e-6)
    timing = reply["server_timing"]
    assert {"decode_ms", "queue_ms", "infer_ms", "total_ms"} <= timing.keys()
    assert 0 <= timing["infer_ms"] <= timing["total_ms"]


def test_history_pads_then_slides_and_resets(server, policy):
    def seen_frames():
        images = policy.last_obs[OBS_IMAGES]  # (1, To, V, 3, h, w)
        return images[0, :, 0, 0, 0, 0].tolist(), policy.last_obs[OBS_STATE][0, :, 0].tolist()

    with PolicyClient(port=server.port) as client:
        assert client.infer(make_obs(10, state=STATE))["episode_start"] == "connection"
        assert seen_frames()[0] == [10, 10]  # first frame repeated to fill To
        assert policy.last_obs[OBS_IS_PAD].tolist() == [[True, False]]
        assert "episode_start" not in client.infer(make_obs(20, state=STATE + 1))
        frames, state = seen_frames()
        assert frames == [10, 20] and state == pytest.approx([0.1, 1.1])
        assert policy.last_obs[OBS_IS_PAD].tolist() == [[False, False]]
        assert client.observe(make_obs(30, state=STATE))["history"] == 2
        n_calls = policy.n_calls
        client.infer(make_obs(40, state=STATE))
        assert seen_frames()[0] == [30, 40] and policy.n_calls == n_calls + 1  # observe ran no forward
        client.reset()
        assert client.infer(make_obs(50, state=STATE))["episode_start"] == "reset"
        assert seen_frames()[0] == [50, 50]
        assert client.infer(make_obs(60, state=STATE, reset=True))["episode_start"] == "reset"
        assert seen_frames()[0] == [60, 60]
    assert policy.n_resets == 0  # the server holds every piece of episode state itself


def test_two_connections_keep_separate_histories(server, policy):
    with PolicyClient(port=server.port) as a, PolicyClient(port=server.port) as b:
        a.infer(make_obs(1, state=STATE))
        b.infer(make_obs(200, state=STATE))
        a.infer(make_obs(2, state=STATE))
        assert policy.last_obs[OBS_IMAGES][0, :, 0, 0, 0, 0].tolist() == [1, 2]
        b.infer(make_obs(201, state=STATE))
        assert policy.last_obs[OBS_IMAGES][0, :, 0, 0, 0, 0].tolist() == [200, 201]


BAD_REQUESTS = [
    (lambda: b"\xc1\x00", "malformed msgpack"),
    (lambda: wire.packb([1, 2, 3]), "must be a map"),
    (lambda: wire.packb({**make_obs(state=STATE), "imgs": 1}), "unknown request keys ['imgs']"),
    (lambda: wire.packb({"prompt": "x", "state": STATE}), "missing key 'images'"),
    (
        lambda: wire.packb({k: v for k, v in make_obs(state=STATE).items() if k != "prompt"}),
        "missing key 'prompt'",
    ),
    (lambda: wire.packb(make_obs(state=STATE, prompt=7)), "'prompt' must be a str"),
    (lambda: wire.packb(make_obs(state=STATE, reset="yes")), "'reset' must be a bool"),
    (
        lambda: wire.packb(
            {**make_obs(state=STATE), "images": {"corner": np.zeros((SIZE, SIZE, 3), np.uint8)}}
        ),
        "missing cameras ['gripperPOV']",
    ),
    (
        lambda: wire.packb({**make_obs(state=STATE), "images": {**make_obs()["images"], "wrist": 0}}),
        "unknown cameras",
    ),
    (
        lambda: wire.packb(
            {
                **make_obs(state=STATE),
                "images": {"corner": np.zeros((3, SIZE, SIZE), np.uint8), "gripperPOV": 0},
            }
        ),
        "channel-first",
    ),
    (
        lambda: wire.packb(
            {**make_obs(state=STATE), "images": {c: np.zeros((SIZE + 1, SIZE, 3), np.uint8) for c in CAMS}}
        ),
        "resize to 32x32",
    ),
    (
        lambda: wire.packb(
            {**make_obs(state=STATE), "images": {c: np.zeros((SIZE, SIZE, 3), np.float32) for c in CAMS}}
        ),
        "dtype float32; expected uint8",
    ),
    (
        lambda: wire.packb({**make_obs(state=STATE), "images": {c: [[0]] for c in CAMS}}),
        "must be a uint8 array",
    ),
    (lambda: wire.packb(make_obs()), "missing key 'state'"),
    (
        lambda: wire.packb(make_obs(state=np.array([0.0, np.nan, np.inf], np.float32))),
        "NaN or inf at indices [1, 2]",
    ),
    (lambda: wire.packb(make_obs(state=np.zeros(5, np.float32))), "this policy takes 3"),
    (lambda: wire.packb(make_obs(state=np.zeros((1, 3), np.float32))), "1-D"),
    (lambda: wire.packb(make_obs(state="0.1")), "'state' must be a 1-D float array"),
    (lambda: wire.packb({"reset": True, "infer": False}), "cannot carry 'infer'"),
    (
        lambda: wire.packb({"x": {b"__ndarray__": True, b"data": b"\x00", b"dtype": "<f4", b"shape": [1]}}),
        "needs 4",
    ),
    (lambda: wire.packb(make_obs(state=STATE, prompt="x" * 5000)), "at most 4096"),
    (lambda: b"\x00" * (64 * 1024 + 1), "exceeds the server's max_message_bytes=65536"),
]


@pytest.mark.parametrize("build, match", BAD_REQUESTS, ids=[m for _, m in BAD_REQUESTS])
def test_bad_request_gets_an_error_naming_it_and_the_next_is_served(raw_ws, build, match):
    ws = raw_ws
    reply = raw_request(ws, build())
    assert match in reply["error"]
    ok = raw_request(ws, wire.packb(make_obs(state=STATE)))
    assert ok["actions"].shape == (15, 4)


def test_text_frame_is_refused(raw_ws):
    assert "text frame" in raw_request(raw_ws, "hello")["error"]


def test_client_raises_the_servers_message(server):
    with PolicyClient(port=server.port) as client:
        with pytest.raises(PolicyServerError, match="NaN or inf"):
            client.infer(make_obs(state=np.full(3, np.nan, np.float32)))
        assert client.infer(make_obs(state=STATE))["actions"].shape == (15, 4)


def test_frame_over_the_hard_limit_closes_only_that_connection(server):
    with PolicyClient(port=server.port) as client:
        with pytest.raises(PolicyServerError, match="code 1009"):
            client.infer({"images": {}, "prompt": "x" * (300 * 1024)})
    with PolicyClient(port=server.port) as client:
        assert client.infer(make_obs(state=STATE))["actions"].shape == (15, 4)


def test_healthz_answers_200(server):
    with urllib.request.urlopen(f"http://127.0.0.1:{server.port}/healthz", timeout=5) as response:
        assert response.status == 200 and response.read() == b"OK\n"


class FailingPolicy(DummyPolicy):
    def predict_trajectory(self, obs, generator=None):
        out = super().predict_trajectory(obs, generator)
        if self.n_calls == 1:
            raise RuntimeError("boom in the forward")
        if self.n_calls == 2:
            return out * float("nan")
        return out


def test_policy_faults_are_reported_and_nan_actions_never_sent():
    policy = FailingPolicy(DummyPolicyConfig(camera_names=CAMS, image_size=SIZE))
    with serve_in_background(policy) as srv, PolicyClient(port=srv.port) as client:
        with pytest.raises(PolicyServerError, match="RuntimeError: boom in the forward"):
            client.infer(make_obs())
        with pytest.raises(PolicyServerError, match="non-finite actions"):
            client.infer(make_obs())
        assert np.isfinite(client.infer(make_obs())["actions"]).all()


def test_event_loop_answers_while_a_slow_forward_runs():
    policy = DummyPolicy(DummyPolicyConfig(camera_names=CAMS, image_size=SIZE, compute_ms=800))
    with serve_in_background(policy) as srv:
        done = {}

        def slow_request():
            with PolicyClient(port=srv.port) as client:
                done["reply"] = client.infer(make_obs())

        worker = threading.Thread(target=slow_request)
        worker.start()
        time.sleep(0.2)  # the forward is running now
        t0 = time.perf_counter()
        with urllib.request.urlopen(f"http://127.0.0.1:{srv.port}/healthz", timeout=5) as response:
            assert response.status == 200
        with PolicyClient(port=srv.port) as other:
            assert other.reset() is None  # a control message needs no forward
        assert time.perf_counter() - t0 < 0.4
        worker.join()
        assert done["reply"]["server_timing"]["infer_ms"] >= 790


def test_policy_batch_layout(server, policy):
    with PolicyClient(port=server.port) as client:
        obs = make_obs(state=STATE)
        obs["images"]["gripperPOV"] = np.arange(SIZE * SIZE * 3, dtype=np.uint8).reshape(SIZE, SIZE, 3)
        client.infer(obs)
    images = policy.last_obs[OBS_IMAGES]
    assert images.dtype == torch.uint8 and tuple(images.shape) == (1, 2, 2, 3, SIZE, SIZE)
    chw = torch.from_numpy(obs["images"]["gripperPOV"]).permute(2, 0, 1)
    assert torch.equal(images[0, 1, 1], chw)  # view order = camera_names, HWC -> CHW


def test_client_accepts_a_uri_and_names_a_missing_server(server):
    with PolicyClient(server.url) as client:
        assert client.uri == server.url and client.get_server_metadata()["policy_name"] == "dummy"
    with pytest.raises(ConnectionError, match="no policy server at ws://127.0.0.1:1 ") as info:
        PolicyClient("127.0.0.1", 1, connect_timeout_s=2)
    message = str(info.value)  # one line: what happened and what to do, no chained traceback
    assert "start one with `robot-dift serve --policy DIR --port 1`" in message and "\n" not in message
    assert info.value.__cause__ is None and info.value.__suppress_context__


def test_client_errors_when_the_server_goes_away_are_one_line(policy):
    with serve_in_background(policy) as srv:
        client = PolicyClient(port=srv.port)
        client.infer(make_obs(state=STATE))
    with pytest.raises(PolicyServerError) as info:  # the server stopped: its close frame said 1001
        client.infer(make_obs(state=STATE))
    message = str(info.value)
    assert message.startswith(f"the server at ws://127.0.0.1:{srv.port} closed the connection (code 1001")
    assert "restart it (robot-dift serve) and reconnect" in message and "\n" not in message
    assert info.value.__cause__ is None and info.value.__suppress_context__
    client.close()


def test_broker_plays_chunks_and_rejects_a_horizon_longer_than_the_chunk(server, policy):
    from robot_dift.serve.client import ActionChunkBroker

    with PolicyClient(port=server.port) as client:
        with pytest.raises(ValueError, match=r"action_horizon must be in 1\.\.15"):
            ActionChunkBroker(client, action_horizon=16)
        broker = ActionChunkBroker(client, action_horizon=3)
        broker.reset()
        steps = [broker.infer(make_obs(10 * i, state=STATE))["actions"] for i in range(7)]
    assert broker.n_plans == 3  # steps 0, 3, 6
    want = expected_dummy_actions(policy.config, 0.0, float(STATE.mean()))[1:4].numpy()
    np.testing.assert_allclose(np.stack(steps[:3]), want, atol=1e-6)
    assert policy.last_obs[OBS_IMAGES][0, :, 0, 0, 0, 0].tolist() == [50, 60]  # frame 5 sent as observe-only
