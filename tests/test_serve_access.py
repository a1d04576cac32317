"""Who may connect: the API key (openpi's `Authorization: Api-Key` header, HTTP 401), the connection
cap (HTTP 503, open connections unaffected), the start-up warning beyond loopback, and requests whose
client has gone (dropped before their forward)."""

import contextlib
import logging
import socket
import struct
import subprocess
import sys
import threading
import time
import urllib.request

import numpy as np
import pytest
import websockets
from websockets.sync.client import connect

from robot_dift.serve import wire
from robot_dift.serve.client import PolicyClient, PolicyServerRefusedError
from robot_dift.serve.dummy import DummyPolicy, DummyPolicyConfig
from robot_dift.serve.server import ServerConfig, serve_in_background

CAMS = ("corner", "gripperPOV")
SIZE = 16
KEY = "k3y-0f-the-lab_robot"


def obs() -> dict:
    return {"images": {c: np.zeros((SIZE, SIZE, 3), np.uint8) for c in CAMS}, "prompt": "push"}


def dummy(**kwargs) -> DummyPolicy:
    return DummyPolicy(DummyPolicyConfig(camera_names=CAMS, image_size=SIZE, **kwargs))


def handshake(url: str, headers=None):
    """The raw handshake: (status, body) of a refusal, or the metadata of an accepted connection."""
    try:
        with connect(url, compression=None, max_size=None, additional_headers=headers, open_timeout=10) as ws:
            return 101, wire.unpackb(ws.recv(timeout=5))
    except websockets.InvalidStatus as err:
        return err.response.status_code, err.response.body


@pytest.fixture(scope="module")
def keyed():
    with serve_in_background(dummy(), config=ServerConfig(api_key=KEY)) as srv:
        yield srv


@pytest.mark.parametrize(
    "headers",
    [
        None,
        {"Authorization": "Api-Key wrong-key"},
        {"Authorization": f"Api-Key {KEY}x"},
        {"Authorization": f"Api-Key {KEY[:-1]}"},
        {"Authorization": f"Bearer {KEY}"},
        {"Authorization": KEY},
        [("Authorization", "Api-Key wrong"), ("Authorization", f"Api-Key {KEY}")],  # two headers
    ],
    ids=["missing", "wrong", "longer", "shorter", "other-scheme", "bare-key", "two-headers"],
)
def test_a_wrong_or_missing_key_gets_401_and_nothing_more(keyed, headers):
    before = keyed.server.stats["connections"]
    status, body = handshake(keyed.url, headers)
    assert status == 401 and body == b"Unauthorized\n"  # no metadata, no hint at the key
    assert keyed.server.stats["connections"] == before  # the handler never ran


def test_the_right_key_is_served_through_policy_client(keyed):
    status, meta = handshake(keyed.url, {"Authorization": f"Api-Key {KEY}"})
    assert status == 101 and meta["camera_names"] == list(CAMS)
    with PolicyClient(port=keyed.port, api_key=KEY) as client:
        assert client.infer(obs())["actions"].shape == (15, 4)


def test_policy_client_says_in_one_line_why_it_was_refused(keyed):
    with pytest.raises(PolicyServerRefusedError) as info:
        PolicyClient(port=keyed.port, api_key="not-the-key", wait_for_server_s=5)
    err = info.value
    assert err.status == 401 and isinstance(err, ConnectionError)
    assert "refused the connection (HTTP 401: Unauthorized); the API key is wrong or missing" in str(err)
    assert "\n" not in str(err) and err.__cause__ is None and err.__suppress_context__


def test_healthz_needs_no_key(keyed):
    with urllib.request.urlopen(f"http://127.0.0.1:{keyed.port}/healthz", timeout=5) as response:
        assert response.status == 200


def test_the_key_never_shows_in_the_config_repr_or_metadata(keyed):
    assert KEY not in repr(keyed.server.config)
    assert KEY not in repr(keyed.server.metadata)


@pytest.mark.parametrize(
    "key, match",
    [
        ("", "empty"),
        ("two words", "outside printable ASCII"),
        ("k\n", "outside printable"),
        ("x" * 5000, "5000"),
    ],
)
def test_a_key_that_cannot_travel_in_a_header_is_refused(key, match):
    with pytest.raises(ValueError, match=match):
        ServerConfig(api_key=key)


def test_connections_beyond_the_cap_get_503_and_the_open_ones_are_unaffected():
    with serve_in_background(dummy(), config=ServerConfig(max_connections=2)) as srv:
        with PolicyClient(port=srv.port) as a, PolicyClient(port=srv.port) as b:
            a.infer(obs())
            status, body = handshake(srv.url)
            assert status == 503
            assert body == b"the server holds its limit of 2 connections (--max-connections); retry later\n"
            with pytest.raises(PolicyServerRefusedError, match=r"HTTP 503: the server holds its limit of 2"):
                PolicyClient(port=srv.port)
            for client in (a, b, a):  # the connections already served go on being served
                assert client.infer(obs())["actions"].shape == (15, 4)
            assert srv.server.stats["refused_full"] == 2
        deadline = time.monotonic() + 5
        while srv.server.open_connections and time.monotonic() < deadline:
            time.sleep(0.01)
        with PolicyClient(port=srv.port) as c, PolicyClient(port=srv.port) as d:  # freed slots are reused
            assert c.infer(obs())["actions"].shape == d.infer(obs())["actions"].shape


def test_a_burst_of_handshakes_admits_exactly_the_cap():
    cap, n = 3, 12
    with serve_in_background(dummy(), config=ServerConfig(max_connections=cap)) as srv:
        start = threading.Barrier(n)
        held = threading.Event()
        outcomes: list = []

        def attempt():
            start.wait()
            try:
                with connect(srv.url, compression=None, max_size=None, open_timeout=10) as ws:
                    ws.recv(timeout=5)
                    outcomes.append(101)
                    held.wait(10)  # keep the slot while the others try
            except websockets.InvalidStatus as err:
                outcomes.append(err.response.status_code)

        threads = [threading.Thread(target=attempt) for _ in range(n)]
        for t in threads:
            t.start()
        deadline = time.monotonic() + 20
        while len(outcomes) < n and time.monotonic() < deadline:
            time.sleep(0.01)
        held.set()
        for t in threads:
            t.join(timeout=15)
    assert sorted(outcomes) == [101] * cap + [503] * (n - cap)


def test_binding_beyond_loopback_without_a_key_warns(caplog):
    caplog.set_level(logging.WARNING, logger="robot_dift.serve.server")
    for host, config, warned in [
        ("127.0.0.1", ServerConfig(), False),
        ("0.0.0.0", ServerConfig(api_key=KEY), False),
        ("0.0.0.0", ServerConfig(), True),
    ]:
        caplog.clear()
        with serve_in_background(dummy(), host=host, config=config):
            pass
        messages = [r.getMessage() for r in caplog.records]
        assert any("beyond loopback WITHOUT an API key" in m for m in messages) == warned, (host, messages)


def test_cli_reads_the_key_file_and_refuses_a_bad_one(tmp_path):
    key_file = tmp_path / "key"
    key_file.write_text(f"{KEY}\n")
    cmd = [sys.executable, "-m", "robot_dift.cli", "serve", "--dummy-policy", "--port", "0"]
    cmd += ["--dummy-image-size", str(SIZE), "--max-connections", "1"]
    proc = subprocess.Popen(
        [*cmd, "--api-key-file", str(key_file)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        line = proc.stdout.readline()
        assert line.startswith("serving on ws://127.0.0.1:"), (
            line,
            proc.stderr.read() if proc.poll() else "",
        )
        port = int(line.rsplit(":", 1)[1])
        assert handshake(f"ws://127.0.0.1:{port}")[0] == 401
        with PolicyClient(port=port, api_key=KEY) as client:
            assert client.infer(obs())["actions"].shape == (15, 4)
            assert handshake(f"ws://127.0.0.1:{port}", {"Authorization": f"Api-Key {KEY}"})[0] == 503
    finally:
        proc.terminate()
        proc.wait(timeout=30)
    (tmp_path / "blank").write_text("\n")
    for extra, message in [
        (["--api-key-file", str(tmp_path / "absent")], "cannot read the API key file"),
        (["--api-key-file", str(tmp_path / "blank")], "the API key is empty"),
        (["--api-key", "a b"], "outside printable ASCII"),
        (["--api-key", "k", "--api-key-file", str(key_file)], "not allowed with argument"),
        (["--max-connections", "-1"], "must be an integer >= 0"),
    ]:
        proc = subprocess.run([*cmd, *extra], capture_output=True, text=True, timeout=60)
        assert proc.returncode != 0 and message in proc.stderr, (extra, proc.stderr[-500:])


def test_a_disconnected_clients_queued_request_is_not_computed():
    """One robot's forward runs 1 s; five others queue a request each, then leave (a close frame or
    a TCP reset). Their rows must never reach the policy: count the rows that went into a forward."""
    policy = dummy(compute_ms=1000)  # sleeps, like a GPU forward: the 2 cores stay free
    with serve_in_background(policy, config=ServerConfig(max_batch=8)) as srv:
        batcher = srv.server.batcher
        first = {}

        def robot():
            with PolicyClient(port=srv.port) as client:
                first["actions"] = client.infer(obs())["actions"]

        runner = threading.Thread(target=robot)
        runner.start()
        deadline = time.monotonic() + 10
        while policy.n_calls == 0 and time.monotonic() < deadline:  # its forward is running
            time.sleep(0.005)
        with contextlib.ExitStack() as stack:
            leavers = []
            for _ in range(5):
                ws = stack.enter_context(connect(srv.url, compression=None, max_size=None))
                ws.recv(timeout=5)
                ws.send(wire.packb(obs()))
                leavers.append(ws)
            deadline = time.monotonic() + 10
            while len(batcher._rows) < 5 and time.monotonic() < deadline:  # queued behind the forward
                time.sleep(0.005)
            assert len(batcher._rows) == 5 and policy.n_calls == 1
            for i, ws in enumerate(leavers):
                if i % 2:  # abortive close: a TCP reset, no close frame
                    ws.socket.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
                    ws.socket.close()
                else:
                    ws.close()
        runner.join(timeout=30)
        assert first["actions"].shape == (15, 4)
        deadline = time.monotonic() + 5
        while srv.server.stats["dropped"] < 5 and time.monotonic() < deadline:
            time.sleep(0.01)
        with PolicyClient(port=srv.port) as client:  # the server goes on serving
            assert client.infer(obs())["actions"].shape == (15, 4)
        stats = dict(srv.server.stats)
    assert batcher.rows_computed == 2, (batcher.rows_computed, stats)  # the first robot's and the last
    assert batcher.forwards == 2 and policy.n_calls == 2
    assert batcher.rows_dropped == 5 and stats["dropped"] == 5
