"""Fuzz the policy server with thousands of random and mutated messages over loopback.

Every message must get a reply (an error naming a problem, or a well-formed answer), the server
must stay up, and a valid request must still be served afterwards.
"""

import json
import time

import numpy as np
import pytest
from websockets.sync.client import connect

from robot_dift.serve import wire
from robot_dift.serve.dummy import DummyPolicy, DummyPolicyConfig
from robot_dift.serve.server import REQUEST_KEYS, ServerConfig, serve_in_background

CAMS = ("corner", "wrist")
SIZE = 8
N_MESSAGES = 4000


def valid_obs(rng) -> dict:
    return {
        "images": {c: rng.integers(0, 256, (SIZE, SIZE, 3), dtype=np.uint8) for c in CAMS},
        "prompt": "open the drawer",
        "state": rng.normal(size=4).astype(np.float32),
    }


def random_value(rng, depth=0):
    kind = rng.integers(0, 12 if depth < 3 else 8)
    if kind == 0:
        return None
    if kind == 1:
        return bool(rng.integers(2))
    if kind == 2:
        return int(rng.integers(-(2**63), 2**63 - 1))
    if kind == 3:
        return float(rng.choice([np.nan, np.inf, -np.inf, rng.normal() * 1e6]))
    if kind == 4:
        return "".join(map(chr, rng.integers(32, 0x2FFF, rng.integers(0, 20))))
    if kind == 5:
        return rng.bytes(int(rng.integers(0, 64)))
    if kind == 6:
        dtype = rng.choice(["|u1", "<f4", "<f8", "|b1", "<i8", ">f2", "|O", "<c8", "<U3", "x"])
        shape = [int(n) for n in rng.integers(-2, 40, rng.integers(0, 4))]
        return {
            b"__ndarray__": True,
            b"data": rng.bytes(int(rng.integers(0, 300))),
            b"dtype": dtype,
            b"shape": shape,
        }
    if kind == 7:
        return rng.normal(size=tuple(rng.integers(1, 5, rng.integers(0, 4)))).astype(
            rng.choice(["f4", "f8", "u1"])
        )
    if kind in (8, 9):
        n = int(rng.integers(0, 5))
        keys = [str(rng.choice([*REQUEST_KEYS, *CAMS, "x", ""])) for _ in range(n)]
        return {k: random_value(rng, depth + 1) for k in keys}
    return [random_value(rng, depth + 1) for _ in range(rng.integers(0, 5))]


def mutate_structure(rng, obs: dict) -> dict:
    obs = {**obs, "images": dict(obs["images"])}
    choice = rng.integers(0, 9)
    if choice == 0:
        obs.pop(str(rng.choice(list(obs))))
    elif choice == 1:
        obs[str(rng.choice(list(obs)))] = random_value(rng)
    elif choice == 2:
        obs["images"][str(rng.choice(CAMS))] = random_value(rng)
    elif choice == 3:
        cam = str(rng.choice(CAMS))
        shape = tuple(int(n) for n in rng.integers(0, SIZE + 3, rng.integers(1, 5)))
        obs["images"][cam] = np.zeros(shape, rng.choice(["u1", "f4", "i2", "b1"]))
    elif choice == 4:
        obs["state"] = obs["state"].copy()
        obs["state"][rng.integers(4)] = rng.choice([np.nan, np.inf, -np.inf])
    elif choice == 5:
        obs["state"] = rng.normal(size=int(rng.integers(0, 8))).astype(rng.choice(["f4", "f8", "i4", "b1"]))
    elif choice == 6:
        obs["images"][str(rng.integers(1000))] = obs["images"].pop(str(rng.choice(CAMS)))
    elif choice == 7:
        obs[str(rng.choice(["reset", "infer"]))] = (
            random_value(rng) if rng.integers(2) else bool(rng.integers(2))
        )
    else:
        obs[str(rng.integers(1000))] = random_value(rng)
    return obs


def mutate_bytes(rng, data: bytes) -> bytes:
    buf = bytearray(data)
    choice = rng.integers(0, 4)
    if choice == 0:  # flip bits, mostly in the headers (the first bytes) where they matter
        for _ in range(rng.integers(1, 8)):
            pos = int(rng.integers(0, min(len(buf), 200) if rng.integers(2) else len(buf)))
            buf[pos] ^= 1 << int(rng.integers(8))
    elif choice == 1:
        del buf[int(rng.integers(0, len(buf))) :]
    elif choice == 2:
        pos = int(rng.integers(0, len(buf)))
        buf[pos:pos] = rng.bytes(int(rng.integers(1, 16)))
    else:
        pos = int(rng.integers(0, len(buf)))
        buf[pos : pos + 8] = bytes([rng.choice([0xC1, 0xDD, 0xDF, 0xC6, 0xDB, 0xFF, 0x00])]) * 8
    return bytes(buf)


def make_message(rng) -> bytes | str:
    kind = rng.integers(0, 10)
    if kind == 0:
        return rng.bytes(int(rng.integers(0, 2000)))
    if kind == 1:
        return wire.packb(random_value(rng))
    if kind == 2 and rng.integers(4) == 0:
        return "".join(map(chr, rng.integers(32, 127, rng.integers(0, 50))))  # a text frame
    if kind <= 5:
        return wire.packb(mutate_structure(rng, valid_obs(rng)))
    if kind <= 8:
        return mutate_bytes(rng, wire.packb(valid_obs(rng)))
    return wire.packb(valid_obs(rng))


def check_reply(reply) -> str:
    if isinstance(reply, str):
        error = json.loads(reply)["error"]
        assert isinstance(error, str) and error
        return "error"
    out = wire.unpackb(reply)
    if "actions" in out:
        assert out["actions"].shape == (15, 3) and np.isfinite(out["actions"]).all()
        return "actions"
    assert out.get("reset") is True or out.get("observed") is True, out
    return "control"


def test_fuzz_thousands_of_messages_then_a_valid_request_is_served():
    policy = DummyPolicy(
        DummyPolicyConfig(camera_names=CAMS, image_size=SIZE, action_dim=3, use_state=True, state_dim=4)
    )
    rng = np.random.default_rng(0)
    counts = {"error": 0, "actions": 0, "control": 0}
    t0 = time.process_time()  # CPU seconds of this process (client and server threads): robust to load
    config = ServerConfig(max_message_bytes=4096, hard_max_message_bytes=2**20)  # larger ones: error replies
    with serve_in_background(policy, config=config) as srv:
        with connect(srv.url, compression=None, max_size=None) as ws:
            wire.unpackb(ws.recv(timeout=5))
            for _ in range(N_MESSAGES):
                ws.send(make_message(rng))
                counts[check_reply(ws.recv(timeout=5))] += 1
        # a fresh connection after the storm: metadata, then a valid inference
        with connect(srv.url, compression=None, max_size=None) as ws:
            assert wire.unpackb(ws.recv(timeout=5))["camera_names"] == list(CAMS)
            ws.send(wire.packb(valid_obs(rng)))
            assert check_reply(ws.recv(timeout=5)) == "actions"
        stats = srv.server.stats
    elapsed = time.process_time() - t0
    assert sum(counts.values()) == N_MESSAGES
    assert counts["error"] > N_MESSAGES / 2 and counts["actions"] > N_MESSAGES / 20, counts
    assert stats["requests"] == N_MESSAGES + 1 and stats["errors"] == counts["error"]
    assert elapsed < 20, f"fuzzing took {elapsed:.1f} CPU seconds"


@pytest.mark.parametrize("seed", range(3))
def test_fuzz_random_descriptors_never_escape_as_non_wire_errors(seed):
    rng = np.random.default_rng(seed)
    for _ in range(500):
        data = wire.packb({"x": random_value(rng)})
        for payload in (data, mutate_bytes(rng, data)):
            try:
                wire.unpackb(payload)
            except wire.WireError:
                pass
