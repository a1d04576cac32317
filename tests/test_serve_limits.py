"""Hostile input costs its sender alone: structural limits through the server, error replies bounded
in bytes, and no in-limit message stalls other connections or grows the server's memory."""

import json
import threading
import time

import msgpack
import numpy as np
import pytest
from websockets.sync.client import connect

from robot_dift.bench import server_load
from robot_dift.serve import wire
from robot_dift.serve.client import PolicyClient
from robot_dift.serve.dummy import DummyPolicy, DummyPolicyConfig
from robot_dift.serve.protocol import error_frame
from robot_dift.serve.server import ServerConfig, serve_in_background

CAMS = ("corner", "gripperPOV")
SIZE = 16
BOUND = 2048  # ServerConfig.max_error_bytes


def valid() -> dict:
    return {"images": {c: np.zeros((SIZE, SIZE, 3), np.uint8) for c in CAMS}, "prompt": "push"}


def descriptor(dtype="|u1", shape=(SIZE, SIZE, 3), data=None) -> dict:
    data = bytes(SIZE * SIZE * 3) if data is None else data
    return {b"__ndarray__": True, b"data": data, b"dtype": dtype, b"shape": list(shape)}


def raw(obj) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


class ChattyFailure(DummyPolicy):
    def predict_trajectory(self, obs, generator=None):
        raise RuntimeError("x" * 100_000)  # a policy fault whose message is huge


def huge_requests() -> dict[str, bytes]:
    big = "k" * 60_000
    return {
        "100k camera names": wire.packb(
            {**valid(), "images": {f"camera-{i:06d}": 0 for i in range(100_000)}}
        ),
        "huge unknown key": wire.packb({**valid(), big: 1}),
        "many unknown keys": wire.packb({**valid(), **{f"key{i}" * 50: 0 for i in range(200)}}),
        "huge camera name": wire.packb(
            {**valid(), "images": {**valid()["images"], big: np.zeros(3, np.uint8)}}
        ),
        "huge bad prompt type": wire.packb({**valid(), "prompt": np.zeros((1000, 1000), np.uint8)}),
        "huge prompt list": wire.packb({**valid(), "prompt": [big] * 50}),
        "too long prompt": wire.packb({**valid(), "prompt": "é" * 30_000}),
        "huge dtype string": raw({"images": {CAMS[0]: descriptor(dtype=big)}}),
        "huge shape": raw({"images": {CAMS[0]: descriptor(shape=[2**40] * 32)}}),
        "huge numpy scalar": raw({"x": {b"__npgeneric__": True, b"data": big, b"dtype": "<f4"}}),
        "state list of strings": wire.packb({**valid(), "state": [big] * 50}),
        "non-ascii camera names": wire.packb(
            {**valid(), "images": {"😀" * 5000 + str(i): 0 for i in range(200)}}
        ),
        "over max_objects": raw([[0] * 1000] * 10),
        "over max_message_bytes": b"\x00" * (4 * 2**20 + 1),
    }


@pytest.fixture(scope="module")
def loose_server():
    """Structural limits opened wide, so each request reaches the request checks, whose messages must
    then be short by themselves; the byte bound holds either way."""
    limits = wire.WireLimits(max_objects=10**6, max_array_len=10**6, max_map_len=10**6, max_str_len=2**20)
    policy = DummyPolicy(DummyPolicyConfig(camera_names=CAMS, image_size=SIZE))
    with serve_in_background(policy, config=ServerConfig(max_message_bytes=4 * 2**20, limits=limits)) as srv:
        yield srv


@pytest.mark.parametrize("name", list(huge_requests()))
def test_every_error_reply_is_bounded_whatever_the_request(loose_server, name):
    request = huge_requests()[name]
    with connect(loose_server.url, compression=None, max_size=None) as ws:
        ws.recv(timeout=5)
        ws.send(request)
        reply = ws.recv(timeout=30)
        assert isinstance(reply, str), name
        assert len(reply.encode()) <= BOUND, (name, len(reply))
        message = json.loads(reply)["error"]
        assert len(message) > 20
        ws.send(wire.packb(valid()))
        assert wire.unpackb(ws.recv(timeout=5))["actions"].shape == (15, 4)  # the next request is served
    if name == "100k camera names":
        assert (
            "unknown cameras 100000 names, the first 4: ['camera-000000'" in message
        )  # a count, not a listing
        assert "missing cameras ['corner', 'gripperPOV']" in message


def test_a_policy_fault_with_a_huge_message_is_bounded():
    policy = ChattyFailure(DummyPolicyConfig(camera_names=CAMS, image_size=SIZE))
    with serve_in_background(policy) as srv, connect(srv.url, compression=None, max_size=None) as ws:
        ws.recv(timeout=5)
        ws.send(wire.packb(valid()))
        reply = ws.recv(timeout=5)
    assert len(reply) <= BOUND and json.loads(reply)["error"].startswith("policy raised RuntimeError: xxx")
    assert "cut to 2048 bytes; 100028 characters in all" in reply


@pytest.mark.parametrize("message", ["a" * 10_000, "😀" * 10_000, '\x00\n"\\' * 3000, "short"])
@pytest.mark.parametrize("bound", [256, 2048])
def test_error_frame_is_valid_json_within_the_bound(message, bound):
    frame = error_frame(message, bound)
    assert len(frame.encode()) <= bound
    text = json.loads(frame)["error"]
    assert text == message or (text.startswith(message[:10]) and "characters in all" in text)


def test_structural_limits_are_served_in_metadata_and_enforced_per_request():
    limits = wire.WireLimits(max_depth=5, max_array_len=16)
    policy = DummyPolicy(DummyPolicyConfig(camera_names=CAMS, image_size=SIZE))
    with serve_in_background(policy, config=ServerConfig(limits=limits)) as srv:
        with connect(srv.url, compression=None, max_size=None) as ws:
            meta = wire.unpackb(ws.recv(timeout=5))
            assert meta["limits"] == {
                "max_objects": 4096,
                "max_depth": 5,
                "max_array_len": 16,
                "max_map_len": 256,
                "max_str_len": 65536,
                "max_bin_len": 2**26,
                "max_error_bytes": 2048,
            }
            for bad, match in [
                ({**valid(), "state": [[[[[1]]]]]}, "deeper than max_depth=5"),
                ({**valid(), "state": list(range(17))}, "array of 17 entries exceeds max_array_len=16"),
                ({"images": {}, "prompt": msgpack.ExtType(3, b"x")}, "ext type"),
            ]:
                ws.send(raw(bad) if "images" not in bad or not bad["images"] else wire.packb(bad))
                assert match in json.loads(ws.recv(timeout=5))["error"]
            ws.send(wire.packb({**valid(), "state": [0.0] * 16}))  # at the limit: served
            assert "actions" in wire.unpackb(ws.recv(timeout=5))


def test_default_limits_follow_max_message_bytes():
    assert ServerConfig(max_message_bytes=2**20).wire_limits.max_bin_len == 2**20
    with pytest.raises(ValueError, match="max_error_bytes must be >= 256"):
        ServerConfig(max_error_bytes=100)


def test_hostile_in_limit_messages_stall_no_other_client_and_grow_no_memory():
    """A probe robot re-plans while another client sends container bombs of ~16 MiB each (what the
    outside probe used: 8-12 s stalls and ~1.2 GB without limits, measured on the old server)."""
    config = server_load.ServerLoadConfig(policy="dummy", compute_ms=0, image_size=64, use_state=False)
    with server_load.ServerProcess(config, None) as srv:
        from robot_dift.serve.client import PolicyClient

        with PolicyClient(port=srv.port) as client:
            metadata = client.get_server_metadata()
        report = server_load.run_hostile(srv, metadata, max_bytes=16 * 2**20, repeats=1)
    shapes = {m["message"] for m in report["messages"]}
    assert {"wide_flat_nils", "deep_nesting", "many_small_maps", "long_str_keys", "nested_ext"} <= shapes
    for m in report["messages"]:
        assert m["probe_round_trip_ms_max"] is None or m["probe_round_trip_ms_max"] < 500, m
        assert m["reply_bytes"] <= BOUND, m
    assert report["server_peak_growth_mib"] < 300, report
    assert sum(m["probe_round_trips_overlapping"] for m in report["messages"]) >= len(shapes)  # the probe ran


def dtype_bomb(dtype: str | bytes) -> bytes:
    """A request whose one camera image is a valid 16x16x3 array but for its dtype string."""
    return raw({"images": {CAMS[0]: descriptor(dtype=dtype)}, "prompt": "x"})


def test_long_dtypes_are_refused_in_milliseconds_while_another_client_is_served():
    """The outside probe's messages: a 16 MiB `u1,u1,...` dtype took 31-50 s to refuse and stalled
    every client 10-17 s. Each is now refused by its length before NumPy parses it. Bounds are loose
    for a loaded 2-core machine (the issue's 10 ms / 100 ms and the figures measured here are in
    docs/measured/server_hardening.json); the old parse takes 0.4 s at 64 KiB alone."""
    policy = DummyPolicy(DummyPolicyConfig(camera_names=CAMS, image_size=SIZE))
    bombs = {
        "64KiB str": dtype_bomb("u1," * (2**16 // 3)),  # a str under max_str_len reaches the dtype check
        "64KiB shape": dtype_bomb("(" + "1," * (2**15 - 3) + ")u1"),
        "16MiB bin": dtype_bomb(b"u1," * ((2**24 - 2**14) // 3)),  # just under max_message_bytes
    }
    with serve_in_background(policy) as srv:
        decode_ms: list[tuple[float, float]] = []  # (wall, CPU) of the server's decode of each message
        decode = srv.server._decode

        def timed_decode(message):
            t0, c0 = time.perf_counter(), time.thread_time()
            try:
                return decode(message)
            finally:
                decode_ms.append(((time.perf_counter() - t0) * 1000, (time.thread_time() - c0) * 1000))

        srv.server._decode = timed_decode
        probe_log: list[tuple[float, float]] = []
        probe_errors: list[BaseException] = []
        stop = threading.Event()

        def probe():
            try:
                with PolicyClient(port=srv.port) as client:
                    while not stop.is_set():
                        t0 = time.perf_counter()
                        client.infer(valid())
                        probe_log.append((t0, time.perf_counter()))
                        time.sleep(0.002)
            except BaseException as err:
                probe_errors.append(err)

        thread = threading.Thread(target=probe, daemon=True)
        thread.start()
        time.sleep(0.3)
        try:
            with connect(srv.url, compression=None, max_size=None) as ws:
                ws.recv(timeout=5)
                for name, message in bombs.items():
                    assert len(message) <= srv.server.config.max_message_bytes
                    cpu = []
                    for _ in range(3):
                        n_decoded = len(decode_ms)
                        t0 = time.perf_counter()
                        ws.send(message)
                        reply = ws.recv(timeout=30)
                        t1 = time.perf_counter()
                        time.sleep(0.05)  # the probe's overlapping round trip ends
                        assert isinstance(reply, str) and len(reply) <= BOUND
                        assert (
                            "is refused: a dtype is a short string like '<f4'" in json.loads(reply)["error"]
                        )
                        (wall_ms, cpu_ms), *_ = decode_ms[n_decoded:]
                        cpu.append(cpu_ms)
                        assert wall_ms < 250, (
                            name,
                            wall_ms,
                        )  # np.dtype alone: ~0.4 s at 64 KiB, minutes at 16 MiB
                        overlapping = [e - s for s, e in probe_log if e >= t0 and s <= t1]
                        assert max(overlapping, default=0) < 1.0, (
                            name,
                            overlapping,
                        )  # the old stall: 10-17 s
                    assert min(cpu) < 10, (name, cpu)  # CPU ms of the decode; the first may page in 16 MiB
        finally:
            stop.set()
            thread.join(timeout=30)
        assert not probe_errors and len(probe_log) > 10  # the other client was served throughout
