"""LIBERO-10 against the real benchmark (needs `pip install -e ".[libero]"`; marked `libero`).

One environment per task is built once (module fixture, grouped by task) and shared by the tests
of that task: LIBERO's construction costs 9-60 s here and a reset 6-20 s (2-core CPU, software GL).
    * every task constructs, resets to init state 0 and steps with the observation contract;
    * every task's goal state, reached by setting object poses / joints, reads as success;
    * frames: upright by the pinhole projection of scene geoms; a LIBERO-layout demo file written
      from the real env replays in the env with the same frames and state;
    * a 2-episode `robot-dift eval` of a tiny saved policy, killed after one episode and resumed.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from robot_dift.data import open_dataset
from robot_dift.data.libero import LiberoHDF5Reader
from robot_dift.sim.base import EnvConfig
from robot_dift.sim.libero_goals import atom_holds, goal_atoms, reach_goal
from robot_dift.sim.registry import make_env
from robot_dift.sim.suites import LIBERO10_TASKS

pytestmark = pytest.mark.libero

SIZE = 32  # small frames: LIBERO renders in software here
CAMERAS = ("agentview", "robot0_eye_in_hand")
REPLAY_TASK = LIBERO10_TASKS[8]  # KITCHEN_SCENE8_put_both_moka_pots_on_the_stove


def _on_worker(k: int):
    """Under pytest-xdist (--dist loadgroup) a group's tests share one worker, so each env is built once."""
    return pytest.mark.xdist_group(f"libero{k % 2}")


@pytest.fixture(
    scope="module",
    params=[
        pytest.param(t, marks=_on_worker(i), id=t.split("/")[1][:40]) for i, t in enumerate(LIBERO10_TASKS)
    ],
)
def task_env(request):
    env = make_env(EnvConfig(request.param, image_size=SIZE, split="eval"))
    yield env
    env.close()


def _bddl_language(path: str) -> str:
    text = Path(path).read_text()
    return " ".join(re.search(r"\(:language\s+([^)]*)\)", text).group(1).split())


def test_task_constructs_resets_to_init_state_0_and_steps(task_env):
    env = task_env
    assert env.num_init_states == 50
    obs, info = env.reset(options={"episode": 0})
    assert info == {"success": False, "episode": 0, "layout_seed": None}
    state = env.sim_state()
    assert np.abs(state - env.init_state(0)).mean() < np.abs(state - env.init_state(1)).mean()
    assert obs["instruction"] == env.instruction == _bddl_language(env.bddl_file)
    assert env.observation_space.contains(obs)
    assert set(obs["images"]) == set(CAMERAS)
    for cam in CAMERAS:
        img = obs["images"][cam]
        assert img.shape == (SIZE, SIZE, 3) and img.dtype == np.uint8 and img.std() > 3
    assert obs["state"].shape == (8,) and obs["state"].dtype == np.float32
    assert abs(obs["state"][6] + obs["state"][7]) < 0.02  # the two gripper fingers, mirrored
    assert env.action_space.shape == (7,)
    for _ in range(3):
        obs2, reward, terminated, truncated, info = env.step(np.array([0.5, 0, 0, 0, 0, 0, -1], np.float32))
    assert env.observation_space.contains(obs2) and not terminated and not truncated
    assert info == {"success": False} and reward == 0.0
    assert obs2["state"][0] > obs["state"][0] + 1e-3  # +x actions moved the end effector along +x
    with pytest.raises(ValueError, match="episode 50 does not exist"):
        env.reset(options={"episode": 50})


def test_goal_state_reads_success_and_the_initial_state_does_not(task_env):
    env = task_env
    env.set_render(True)
    env.reset(options={"episode": 0})
    atoms = goal_atoms(env)
    assert atoms and not env._success()
    assert not all(atom_holds(env, a) for a in atoms)
    reach_goal(env)
    assert all(atom_holds(env, a) for a in atoms), [(a, atom_holds(env, a)) for a in atoms]
    assert env._success() and env.libero_env.check_success()


# ------------------------------------------------------------------ orientation and demo files
@pytest.fixture(scope="module")
def replay_env():
    env = make_env(EnvConfig(REPLAY_TASK, image_size=64, split="eval"))
    yield env
    env.close()


@_on_worker(0)
def test_frames_are_upright_by_the_camera_model(replay_env):
    """Segmentation pixels of each geom vs the pinhole projection of its centre (MuJoCo cameras
    look down -z, +y up): only the adapter's orientation (rows reversed) makes them agree."""
    import mujoco

    env, size = replay_env, 64
    env.set_render(True)
    env.reset(options={"episode": 0})
    sim = env.libero_env.sim
    model, data = sim.model._model, sim.data._data
    for cam in CAMERAS:
        seg = sim.render(camera_name=cam, width=size, height=size, segmentation=True)[::-1]  # as upright
        cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, cam)
        rot, pos = data.cam_xmat[cid].reshape(3, 3), data.cam_xpos[cid]
        f = 0.5 * size / np.tan(np.deg2rad(model.cam_fovy[cid]) / 2)
        err, err_rot180 = [], []
        for g in range(model.ngeom):
            mask = (seg[..., 0] == mujoco.mjtObj.mjOBJ_GEOM) & (seg[..., 1] == g)
            p = (data.geom_xpos[g] - pos) @ rot  # camera frame
            if not 10 <= mask.sum() <= 0.05 * size * size or p[2] >= 0:
                continue
            proj = np.array([size / 2 + f * p[0] / -p[2], size / 2 - f * p[1] / -p[2]])  # (col, row)
            rows, cols = np.nonzero(mask)
            err.append(np.hypot(*(proj - [cols.mean() + 0.5, rows.mean() + 0.5])))
            rows, cols = np.nonzero(mask[:, ::-1])  # what a 180-degree rotation would show
            err_rot180.append(np.hypot(*(proj - [cols.mean() + 0.5, rows.mean() + 0.5])))
        assert len(err) >= 5, cam
        assert np.median(err) < 0.1 * size, (cam, np.median(err))  # near-field geoms: centroid != centre
        assert np.median(err_rot180) > 3 * np.median(err), (cam, np.median(err_rot180))
        # the observation is that view, the same way up (robosuite samples it one sub-step earlier)
        seen = env._observation()["images"][cam].astype(int)
        raw = sim.render(camera_name=cam, width=size, height=size).astype(int)
        assert np.abs(seen - raw[::-1]).mean() < 1.0 < np.abs(seen - raw[::-1, ::-1]).mean()


def _record_demo(env, path: Path, steps: int = 12) -> np.ndarray:
    """A demo written as LIBERO's create_dataset.py writes one, from the real env's raw observations."""
    from robosuite.utils.transform_utils import quat2axisangle

    env.set_render(True)
    env.reset(options={"episode": 0})
    start = env.sim_state()
    env.restore_state(start)
    rng = np.random.default_rng(0)
    actions = np.clip(np.cumsum(rng.normal(0, 0.15, (steps, 7)), axis=0), -1, 1)
    actions[:, 6] = -1.0
    cols = {
        k: [] for k in ("agentview_rgb", "eye_in_hand_rgb", "ee_states", "gripper_states", "joint_states")
    }
    states = []
    for action in actions:
        raw = env._raw
        cols["agentview_rgb"].append(raw["agentview_image"])  # raw, as LIBERO stores them
        cols["eye_in_hand_rgb"].append(raw["robot0_eye_in_hand_image"])
        quat = np.array(raw["robot0_eef_quat"], dtype=np.float64)
        cols["ee_states"].append(np.hstack([raw["robot0_eef_pos"], quat2axisangle(quat)]))
        cols["gripper_states"].append(raw["robot0_gripper_qpos"])
        cols["joint_states"].append(raw["robot0_joint_pos"])
        states.append(env.sim_state())
        env.step(action)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["problem_info"] = json.dumps(
            {"problem_name": "libero_kitchen_tabletop_manipulation", "language_instruction": env.instruction}
        )
        data.attrs["env_args"] = json.dumps(
            {"env_name": "libero", "env_kwargs": {"camera_names": list(CAMERAS)}}
        )
        data.attrs["bddl_file_name"] = env.bddl_file
        demo = data.create_group("demo_0")
        demo.attrs["num_samples"] = steps
        for key, values in cols.items():
            demo.create_dataset(f"obs/{key}", data=np.stack(values))
        demo.create_dataset("actions", data=actions)
        demo.create_dataset("states", data=np.stack(states))
        demo.create_dataset("rewards", data=np.zeros(steps, np.uint8))
        demo.create_dataset("dones", data=np.eye(1, steps, steps - 1, dtype=np.uint8)[0])
    return actions


@_on_worker(0)
def test_demo_file_replays_with_the_env_frames_and_state(replay_env, tmp_path):
    env, path = replay_env, tmp_path / "KITCHEN_SCENE8_put_both_moka_pots_on_the_stove_demo.hdf5"
    actions = _record_demo(env, path)
    reader = open_dataset(path)
    assert isinstance(reader, LiberoHDF5Reader) and reader.instruction(0) == env.instruction
    with h5py.File(path) as f:
        start = f["data/demo_0/states"][0]
    env.reset(options={"episode": 0})
    obs = env.restore_state(start)  # LIBERO's replay: set the demo's first state, step its actions
    frames = {cam: [obs["images"][cam]] for cam in CAMERAS}
    states = [obs["state"]]
    for action in actions[:-1]:
        obs, *_ = env.step(action)
        for cam in CAMERAS:
            frames[cam].append(obs["images"][cam])
        states.append(obs["state"])
    for cam in CAMERAS:
        from_file = reader.read_images(0, cam)
        np.testing.assert_array_equal(np.stack(frames[cam]), from_file)
        mirrored = open_dataset(path, flip="rotate180").read_images(0, cam)
        assert np.abs(mirrored.astype(int) - from_file).mean() > 10  # the orientation is what matched
    np.testing.assert_allclose(np.stack(states), reader.read_state(0), atol=1e-5)


# ------------------------------------------------------------------ evaluation, killed and resumed
@_on_worker(1)
def test_two_episode_eval_resumes_after_a_kill_without_duplicates(tmp_path):
    from helpers import tiny_policy

    policy = tiny_policy(camera_names=CAMERAS, action_dim=7, use_state=True, state_dim=8)
    policy.save_pretrained(tmp_path / "policy")
    out = tmp_path / "eval"
    task = LIBERO10_TASKS[0]
    cmd = [sys.executable, "-m", "robot_dift.cli", "eval", "--policy", str(tmp_path / "policy")]
    cmd += [
        "--tasks",
        task,
        "--episodes",
        "2",
        "--max-steps",
        "16",
        "--batch-episodes",
        "1",
        "--out",
        str(out),
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=dict(os.environ))
    records = out / "episodes.jsonl"
    deadline = time.time() + 900
    while time.time() < deadline and proc.poll() is None:
        if records.exists() and records.read_text().count("\n") >= 1:
            break
        time.sleep(0.2)
    assert proc.poll() is None, proc.stdout.read().decode()[-3000:]  # still running: episode 2 under way
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    first = [json.loads(line) for line in records.read_text().splitlines()]
    assert [(r["task"], r["episode"]) for r in first] == [(task, 0)]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert "resuming" in done.stdout + done.stderr
    recs = [json.loads(line) for line in records.read_text().splitlines()]
    assert sorted((r["task"], r["episode"]) for r in recs) == [(task, 0), (task, 1)]
    assert recs[0] == first[0]  # the killed run's record is kept as it was
    calls = -(-16 // policy.n_action_steps)  # one plan per Ta executed actions, 16-step cap
    assert all(r["steps"] == 16 and r["policy_calls"] == calls and not r["success"] for r in recs)
    results = json.loads((out / "results.json").read_text())
    assert results["complete"] and results["tasks"][task]["episodes"] == 2
    assert "Table 3a" in (out / "results.md").read_text()
