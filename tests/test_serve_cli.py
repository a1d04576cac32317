"""`robot-dift serve` from the command line, and the real Robot-DIFT policy behind the server."""

import os
import signal
import subprocess
import sys

import numpy as np
import pytest

from robot_dift.serve.client import PolicyClient
from robot_dift.serve.server import ServerConfig, serve_in_background


def test_cli_serves_until_sigint():
    cmd = [
        sys.executable,
        "-m",
        "robot_dift.cli",
        "serve",
        "--dummy-policy",
        "--port",
        "0",
        "--dummy-image-size",
        "16",
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()  # "serving on ws://127.0.0.1:PORT"
        assert line.startswith("serving on ws://127.0.0.1:"), (
            line,
            proc.stderr.read() if proc.poll() else "",
        )
        port = int(line.rsplit(":", 1)[1])
        with PolicyClient(port=port) as client:
            assert client.get_server_metadata()["image_size"] == 16
            image = np.zeros((16, 16, 3), np.uint8)
            reply = client.infer({"images": {"corner": image, "gripperPOV": image}, "prompt": ""})
            assert reply["actions"].shape == (15, 4)
        os.kill(proc.pid, signal.SIGINT)
        assert proc.wait(timeout=30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()


@pytest.mark.parametrize(
    "argv, message",
    [
        (["serve"], "one of the arguments --policy --dummy-policy is required"),
        (
            ["serve", "--policy", "x", "--dummy-compute-ms", "5"],
            "--dummy-compute-ms only apply with --dummy-policy",
        ),
        (["serve", "--dummy-policy", "--max-message-mb", "-1"], "must be a positive number"),
        (["serve", "--dummy-policy", "--dtype", "bf16"], "--dtype only apply with --policy"),
        (["serve", "--dummy-policy", "--max-batch", "0"], "must be an integer >= 1"),
        (["serve", "--dummy-policy", "--batch-wait-ms", "-1"], "must be a number >= 0"),
        (
            ["serve", "--dummy-policy", "--stateless", "--reset-after-idle", "2"],
            "no effect on a stateless server",
        ),
    ],
)
def test_cli_rejects_bad_arguments(argv, message):
    proc = subprocess.run(
        [sys.executable, "-m", "robot_dift.cli", *argv], capture_output=True, text=True, timeout=60
    )
    assert proc.returncode != 0 and message in proc.stderr


def test_cli_serves_a_policy_folder_through_the_deployed_path(tmp_path):
    from helpers import tiny_policy

    tiny_policy().save_pretrained(tmp_path / "policy")
    cmd = [
        sys.executable,
        "-m",
        "robot_dift.cli",
        "serve",
        "--policy",
        str(tmp_path / "policy"),
        "--port",
        "0",
    ]
    proc = subprocess.Popen(
        [*cmd, "--dtype", "bf16", "--stateless", "--max-batch", "4", "--seed", "1"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        line = proc.stdout.readline()
        assert line.startswith("serving on ws://127.0.0.1:"), (
            line,
            proc.stderr.read() if proc.poll() else "",
        )
        with PolicyClient(port=int(line.rsplit(":", 1)[1])) as client:
            meta = client.get_server_metadata()
            assert meta["stateless"] is True and meta["max_frames_per_request"] == meta["n_obs_steps"]
            s = meta["image_size"]
            stack = np.zeros((meta["n_obs_steps"], s, s, 3), np.uint8)
            request = {"images": {c: stack for c in meta["camera_names"]}, "prompt": "push"}
            first, again = client.infer(request)["actions"], client.infer(request)["actions"]
            assert first.shape == (meta["actions_length"], meta["action_dim"]) and np.isfinite(first).all()
            np.testing.assert_array_equal(first, again)  # stateless + seed: each request starts afresh
        os.kill(proc.pid, signal.SIGINT)
        assert proc.wait(timeout=30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()


def test_real_tiny_policy_behind_the_server(tmp_path):
    from helpers import tiny_policy

    from robot_dift.policy import load_policy

    tiny_policy(use_state=True, state_dim=4).save_pretrained(tmp_path / "policy")
    policy = load_policy(tmp_path / "policy")
    with serve_in_background(policy, config=ServerConfig(seed=7)) as srv:
        episodes = []
        for _ in range(2):  # two robots, one episode each, the same observations
            with PolicyClient(port=srv.port) as client:
                meta = client.get_server_metadata()
                s = meta["image_size"]
                rng = np.random.default_rng(0)
                obs = {
                    "images": {
                        c: rng.integers(0, 256, (s, s, 3), dtype=np.uint8) for c in meta["camera_names"]
                    },
                    "prompt": "press the button",
                    "state": np.zeros(4, np.float32),
                }
                episodes.append([client.infer(obs)["actions"] for _ in range(2)])
    assert meta["state_dim"] == 4 and meta["actions_length"] == policy.horizon - policy.n_obs_steps + 1
    (a1, a2), (b1, b2) = episodes
    assert a1.shape == (meta["actions_length"], meta["action_dim"]) and np.isfinite(a1).all()
    np.testing.assert_array_equal(a1, b1)  # seeded per episode: same observations, same actions
    np.testing.assert_array_equal(a2, b2)
    assert not np.array_equal(a1, a2)  # the noise moves on within an episode
