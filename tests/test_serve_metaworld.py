"""A MetaWorld episode through server + client over loopback (dummy policy, a few steps)."""

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np

from robot_dift.constants import OBS_IMAGES, OBS_STATE
from robot_dift.serve.client import ActionChunkBroker, PolicyClient
from robot_dift.serve.dummy import DummyPolicy, DummyPolicyConfig, expected_dummy_actions
from robot_dift.serve.remote_rollout import run_remote_episode
from robot_dift.serve.server import serve_in_background

REPO = Path(__file__).resolve().parents[1]


class RecordingEnv:
    """Wraps an env and keeps every observation it hands out and every action it gets."""

    def __init__(self, env):
        self.env, self.observations, self.actions = env, [], []

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self.observations = [obs]
        return obs, info

    def step(self, action):
        self.actions.append(np.array(action))
        out = self.env.step(action)
        self.observations.append(out[0])
        return out


def test_metaworld_episode_over_loopback():
    from robot_dift.sim.base import EnvConfig
    from robot_dift.sim.registry import make_env

    config = DummyPolicyConfig(
        camera_names=("corner", "gripperPOV"), image_size=48, use_state=True, state_dim=4
    )
    policy = DummyPolicy(config)
    env = RecordingEnv(
        make_env(EnvConfig("button-press-topdown-v3", image_size=48, split="eval", max_steps=50))
    )
    try:
        with serve_in_background(policy) as srv, PolicyClient(port=srv.port) as client:
            broker = ActionChunkBroker(client, action_horizon=8)
            episode = run_remote_episode(env, broker, episode=0, max_steps=12, stop_on_success=False)
    finally:
        env.env.close()
    assert episode.steps == 12 and episode.plans == 2 and len(episode.plan_latency_ms) == 2
    assert len(env.actions) == 12 and all(a.shape == (4,) for a in env.actions)

    # step 0: the chunk predicted from the first frame, played from index To-1
    obs0 = env.observations[0]
    frame_mean = np.mean([obs0["images"][c].astype(np.float64).mean() for c in config.camera_names])
    want = expected_dummy_actions(config, frame_mean, float(obs0["state"].mean()))[1:].numpy()
    np.testing.assert_allclose(np.stack(env.actions[:8]), want[:8], atol=1e-5)

    # the re-plan at step 8 saw the consecutive frames 7 and 8 (frame 7 sent as "infer": False)
    seen = policy.last_obs[OBS_IMAGES][0]  # (To, V, 3, h, w)
    for slot, step in enumerate((7, 8)):
        for v, cam in enumerate(config.camera_names):
            np.testing.assert_array_equal(
                seen[slot, v].permute(1, 2, 0).numpy(), env.observations[step]["images"][cam]
            )
        np.testing.assert_allclose(
            policy.last_obs[OBS_STATE][0, slot].numpy(), env.observations[step]["state"]
        )


def test_example_script_runs_an_episode(tmp_path):
    out = tmp_path / "episode.json"
    cmd = [
        sys.executable,
        str(REPO / "examples" / "serve_metaworld.py"),
        "--dummy-policy",
        "--max-steps",
        "10",
    ]
    proc = subprocess.run([*cmd, "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    result = json.loads(out.read_text())
    assert result["episodes"][0]["steps"] == 10 and result["episodes"][0]["plans"] == 2
    assert "success rate" in proc.stdout


def test_example_keeps_the_finished_episodes_when_the_server_dies(tmp_path):
    """A real `robot-dift serve` process killed (SIGKILL, no close frame) after the first episode: the
    example prints one line saying what happened, keeps episode 0's summary, and exits 1."""
    server = subprocess.Popen(
        [sys.executable, "-m", "robot_dift.cli", "serve", "--dummy-policy", "--port", "0"]
        + ["--dummy-image-size", "32", "--dummy-compute-ms", "30"],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    out = tmp_path / "summary.json"
    example = None
    try:
        line = server.stdout.readline()
        assert line.startswith("serving on ws://127.0.0.1:"), line
        port = int(line.rsplit(":", 1)[1])
        example = subprocess.Popen(
            [sys.executable, str(REPO / "examples" / "serve_metaworld.py"), "--connect", f"127.0.0.1:{port}"]
            + ["--episodes", "4", "--max-steps", "60", "--out", str(out)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        lines = []
        for line in example.stdout:  # kill the server as soon as the first episode is reported
            lines.append(line)
            if line.startswith("episode 0:"):
                os.kill(server.pid, signal.SIGKILL)
                break
        stdout, stderr = example.communicate(timeout=120)
        lines.extend(stdout.splitlines(keepends=True))
    finally:
        for proc in (server, example):
            if proc is not None and proc.poll() is None:
                proc.kill()
    assert example.returncode == 1, stderr
    assert stderr.count("\n") == 1 and "Traceback" not in stderr, stderr
    assert stderr.startswith(
        "serve_metaworld.py: stopped after 1 of 4 episode(s): the server at ws://127.0.0.1:"
    )
    assert "closed the connection" in stderr and "the summary of the 1 finished episode(s) is above" in stderr
    assert any(line.startswith("success rate") and "over 1 episode(s)" in line for line in lines), lines
    result = json.loads(out.read_text())
    assert [e["episode"] for e in result["episodes"]] == [0] and result["episodes_requested"] == 4
    assert "closed the connection" in result["error"] and result["server"]["camera_names"]


def test_example_without_a_server_says_so_in_one_line():
    proc = subprocess.run(
        [sys.executable, str(REPO / "examples" / "serve_metaworld.py"), "--connect", "127.0.0.1:1"]
        + ["--wait-for-server", "0"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    assert proc.stderr.count("\n") == 1, proc.stderr
    assert "stopped after 0 of 1 episode(s): no policy server at ws://127.0.0.1:1 " in proc.stderr
