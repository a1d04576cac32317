"""Interop: PyPI's openpi-client (WebsocketClientPolicy, ActionChunkBroker) drives our server.

openpi-client pins numpy < 2, so it runs in its own virtualenv (scripts/setup_openpi_client_venv.sh,
default .venv-openpi; created on first use, ~10 s with PyPI reachable) in a subprocess, against a
server in this process on loopback. Every test here needs that venv, so the whole file is marked
`network` (out of the default run; `pytest -m network` runs it). Without PyPI and without that venv
the tests are skipped, and the skip reason says why.
"""

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

from robot_dift.serve.dummy import DummyPolicy, DummyPolicyConfig, expected_dummy_actions
from robot_dift.serve.server import ServerConfig, serve_in_background

pytestmark = pytest.mark.network  # builds the openpi-client venv from the package index

REPO = Path(__file__).resolve().parents[1]

# Runs inside the openpi-client venv: only openpi_client, numpy (< 2) and the standard library.
DRIVER = r"""
import json, sys
import numpy as np
from openpi_client import image_tools
from openpi_client.action_chunk_broker import ActionChunkBroker
from openpi_client.websocket_client_policy import WebsocketClientPolicy

port = int(sys.argv[1])
out = {"numpy": np.__version__}
client = WebsocketClientPolicy(host="127.0.0.1", port=port)
meta = client.get_server_metadata()
out["metadata"] = {k: meta[k] for k in ("camera_names", "image_size", "actions_length", "action_dim")}
size = meta["image_size"]

def obs(value, **extra):
    # a 480x640 camera frame resized on the client, as openpi's examples do
    frame = np.full((480, 640, 3), value, dtype=np.uint8)
    images = {c: image_tools.convert_to_uint8(image_tools.resize_with_pad(frame, size, size)) for c in meta["camera_names"]}
    return {"images": images, "prompt": "push the puck", "state": np.array([0.5, -0.5], np.float32), **extra}

reply = client.infer(obs(64, reset=True))
out["actions"] = reply["actions"].tolist()
out["actions_dtype"] = str(reply["actions"].dtype)
out["timing_keys"] = sorted(reply["server_timing"])
try:
    client.infer({"images": {}, "prompt": "x"})
    out["error"] = None
except RuntimeError as err:  # openpi-client raises on the server's text-frame error reply
    out["error"] = str(err)
out["after_error_shape"] = list(client.infer(obs(64))["actions"].shape)

broker = ActionChunkBroker(client, action_horizon=8)
steps = [broker.infer(obs(64))["actions"].tolist() for _ in range(20)]
out["broker_steps"] = steps
print(json.dumps(out))
"""


@pytest.fixture(scope="module")
def openpi_python() -> str:
    venv = os.environ.get("OPENPI_CLIENT_VENV", str(REPO / ".venv-openpi"))
    proc = subprocess.run(
        ["bash", str(REPO / "scripts" / "setup_openpi_client_venv.sh"), venv],
        capture_output=True,
        text=True,
        timeout=600,
    )
    if proc.returncode != 0:
        pytest.skip(
            f"openpi-client venv {venv} could not be created (needs PyPI once): {proc.stderr.strip()[-400:]}; "
            f"run scripts/setup_openpi_client_venv.sh"
        )
    return proc.stdout.strip().splitlines()[-1]


def test_openpi_client_drives_our_server(openpi_python, tmp_path):
    config = DummyPolicyConfig(camera_names=("exterior", "wrist"), image_size=32, use_state=True, state_dim=2)
    policy = DummyPolicy(config)
    driver = tmp_path / "openpi_driver.py"
    driver.write_text(DRIVER)
    with serve_in_background(policy) as srv:
        proc = subprocess.run(
            [openpi_python, str(driver), str(srv.port)], capture_output=True, text=True, timeout=120
        )
        assert proc.returncode == 0, proc.stderr
        stats = dict(srv.server.stats)
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["numpy"].startswith("1."), "openpi-client's own numpy < 2 environment"
    assert out["metadata"] == {
        "camera_names": ["exterior", "wrist"],
        "image_size": 32,
        "actions_length": 15,
        "action_dim": 4,
    }

    # resize_with_pad letterboxes 480x640 into 32x32: rows 4..27 hold the frame, the rest is black
    frame_mean = 64 * (24 * 32) / (32 * 32)
    want = expected_dummy_actions(config, frame_mean, 0.0)[1:].numpy()  # indices To-1..H-1
    np.testing.assert_allclose(np.array(out["actions"]), want, atol=1e-5)
    assert out["actions_dtype"] == "float32"
    assert {"infer_ms", "queue_ms", "decode_ms", "total_ms"} <= set(out["timing_keys"])

    assert out["error"] is not None and "missing cameras ['exterior', 'wrist']" in out["error"]
    assert out["after_error_shape"] == [15, 4]

    steps = np.array(out["broker_steps"])  # (20, Da): chunks of 8 played out step by step
    assert steps.shape == (20, 4)
    np.testing.assert_allclose(steps[:8], want[:8], atol=1e-5)
    np.testing.assert_allclose(steps[8:16], want[:8], atol=1e-5)  # same observation -> same chunk
    assert stats["inferences"] == 2 + 3  # two direct calls + ceil(20 / 8) broker re-plans
    assert stats["errors"] == 1


# Two episodes on ONE openpi connection; openpi's reset() sends nothing. Ports: stateless server,
# --reset-after-idle server, default server; every server seeded, serving the same tiny policy.
EPISODES_DRIVER = r"""
import collections, json, sys, time
import numpy as np
from openpi_client.action_chunk_broker import ActionChunkBroker
from openpi_client.websocket_client_policy import WebsocketClientPolicy

stateless_port, idle_port, default_port = map(int, sys.argv[1:4])
rng = np.random.default_rng(0)
cams = WebsocketClientPolicy(host="127.0.0.1", port=default_port).get_server_metadata()["camera_names"]
episode_frames = [[{c: rng.integers(0, 256, (64, 64, 3), dtype=np.uint8) for c in cams} for _ in range(12)]
                  for _ in range(2)]

def first_chunk(port, frames, prompt="push the button"):
    return WebsocketClientPolicy(host="127.0.0.1", port=port).infer({"images": frames[0], "prompt": prompt})["actions"]

def run_stateful(port, gap_s, prompt2):
    client = WebsocketClientPolicy(host="127.0.0.1", port=port)
    broker = ActionChunkBroker(client, action_horizon=8)
    firsts, warnings = [], []
    for e, prompt in enumerate(["push the button", prompt2]):
        broker.reset()  # sends nothing to the server
        if e:
            time.sleep(gap_s)  # the robot is reset between episodes
        for t, frames in enumerate(episode_frames[e]):
            out = broker.infer({"images": frames, "prompt": prompt})
            if t == 0:
                firsts.append(client_reply(broker))
                warnings.append(out.get("warning"))
    return firsts, warnings

def client_reply(broker):
    return broker._last_results["actions"].tolist()

def run_stateless(port):
    client = WebsocketClientPolicy(host="127.0.0.1", port=port)
    meta = client.get_server_metadata()
    broker = ActionChunkBroker(client, action_horizon=8)
    firsts = []
    for e in range(2):
        broker.reset()
        window = collections.deque(maxlen=meta["max_frames_per_request"])  # the client keeps the frames
        for t, frames in enumerate(episode_frames[e]):
            window.append(frames)
            stacks = {c: np.stack([f[c] for f in window]) for c in cams}  # (K, h, w, 3), oldest first
            broker.infer({"images": stacks, "prompt": "push the button"})
            if t == 0:
                firsts.append(client_reply(broker))
    return firsts

out = {"fresh": {name: first_chunk(port, episode_frames[1]).tolist()
                 for name, port in (("stateless", stateless_port), ("idle", idle_port), ("default", default_port))}}
out["stateless"] = run_stateless(stateless_port)
out["idle"], out["idle_warnings"] = run_stateful(idle_port, 0.6, "push the button")
out["default"], out["default_warnings"] = run_stateful(default_port, 0.0, "open the drawer")
out["fresh_default_prompt2"] = first_chunk(default_port, episode_frames[1], "open the drawer").tolist()
print(json.dumps(out))
"""


def test_two_episodes_on_one_openpi_connection(openpi_python, tmp_path):
    from helpers import tiny_policy

    from robot_dift.serve.server import load_served_policy

    torch = pytest.importorskip("torch")
    torch.manual_seed(0)
    tiny_policy(camera_names=("exterior", "wrist")).save_pretrained(tmp_path / "p")
    policy = load_served_policy(str(tmp_path / "p"))
    driver = tmp_path / "episodes_driver.py"
    driver.write_text(EPISODES_DRIVER)
    configs = [
        ServerConfig(seed=1, stateless=True),
        ServerConfig(seed=1, reset_after_idle_s=0.4),
        ServerConfig(seed=1),
    ]
    with (
        serve_in_background(policy, config=configs[0]) as a,
        serve_in_background(policy, config=configs[1]) as b,
        serve_in_background(policy, config=configs[2]) as c,
    ):
        proc = subprocess.run(
            [openpi_python, str(driver), str(a.port), str(b.port), str(c.port)],
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert proc.returncode == 0, proc.stderr
        stats = {name: dict(s.server.stats) for name, s in (("stateless", a), ("idle", b), ("default", c))}
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    # the documented modes: episode 2's first chunk equals a fresh connection's
    for mode in ("stateless", "idle"):
        np.testing.assert_allclose(out[mode][1], out["fresh"][mode], atol=1e-6, err_msg=mode)
        assert not np.allclose(out[mode][0], out[mode][1])  # different observations, different actions
    assert stats["idle"]["idle_resets"] == 1 and out["idle_warnings"] == [None, None]
    # the default server cannot see the boundary: it keeps episode 1's frame and noise state, and says so
    leak = np.abs(np.array(out["default"][1]) - np.array(out["fresh_default_prompt2"])).max()
    assert leak > 1e-3
    assert out["default_warnings"][0] is None and "prompt changed" in out["default_warnings"][1]
    assert stats["default"]["warnings"] == 1


# The unmodified openpi client against a server started with an API key: `api_key=` is served, a
# wrong or missing key is refused in the handshake (websockets raises InvalidStatus, HTTP 401).
AUTH_DRIVER = r"""
import json, sys
import numpy as np
import websockets
from openpi_client.websocket_client_policy import WebsocketClientPolicy

port, key = int(sys.argv[1]), sys.argv[2]
out = {}
for name, api_key in (("wrong", key + "-not"), ("missing", None)):
    try:
        WebsocketClientPolicy(host="127.0.0.1", port=port, api_key=api_key)
        out[name] = "served"
    except websockets.InvalidStatus as err:
        out[name] = err.response.status_code
client = WebsocketClientPolicy(host="127.0.0.1", port=port, api_key=key)
meta = client.get_server_metadata()
images = {c: np.zeros((meta["image_size"], meta["image_size"], 3), np.uint8) for c in meta["camera_names"]}
out["right"] = list(client.infer({"images": images, "prompt": "push"})["actions"].shape)
print(json.dumps(out))
"""


def test_openpi_client_with_the_right_api_key_is_served_and_a_wrong_one_gets_401(openpi_python, tmp_path):
    key = "lab-key_0123456789"
    policy = DummyPolicy(DummyPolicyConfig(camera_names=("exterior", "wrist"), image_size=16))
    driver = tmp_path / "auth_driver.py"
    driver.write_text(AUTH_DRIVER)
    with serve_in_background(policy, config=ServerConfig(api_key=key)) as srv:
        proc = subprocess.run(
            [openpi_python, str(driver), str(srv.port), key], capture_output=True, text=True, timeout=120
        )
        assert proc.returncode == 0, proc.stderr
        stats = dict(srv.server.stats)
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out == {"wrong": 401, "missing": 401, "right": [15, 4]}
    assert stats["refused_auth"] == 2 and stats["connections"] == 1 and stats["inferences"] == 1
