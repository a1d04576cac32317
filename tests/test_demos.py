"""`robot-dift demos`: exact robomimic layout, obs-before-action pairs, resume without duplicates."""

import dataclasses
import json

import h5py
import numpy as np
import pytest

from robot_dift.cli import main
from robot_dift.sim.base import EnvConfig
from robot_dift.sim.cli import register_cli
from robot_dift.sim.demos import EPISODE_FIELDS, DemoConfig, generate_demos, shard_path
from robot_dift.sim.instructions import METAWORLD_INSTRUCTIONS
from robot_dift.sim.layouts import SPLIT_SPAN
from robot_dift.sim.metaworld_env import MetaWorldEnv

TASKS = ("handle-press-v3", "coffee-button-v3")  # the experts' shortest episodes (~30-40 steps)


def _config(tmp_path, episodes, **kw):
    kw = {"image_size": 64, "max_steps": 120, "steps_after_success": 3, "keep_shards": True} | kw
    return DemoConfig(tasks=TASKS, episodes=episodes, out=str(tmp_path / "demos.hdf5"), **kw)


def _demo_seeds(path):
    with h5py.File(path, "r") as f:
        return [(f["data"][d].attrs["task"], int(f["data"][d].attrs["seed"])) for d in sorted(f["data"])]


def test_demos_write_the_exact_robomimic_layout(tmp_path):
    config = _config(tmp_path, episodes=2, keep_shards=False)
    summary = generate_demos(config, progress=False)
    assert not config.shard_dir.exists()  # shards removed after the final file is in place
    assert {t: s["kept"] for t, s in summary["tasks"].items()} == {t: 2 for t in TASKS}
    with h5py.File(config.out, "r") as f:
        assert set(f) == {"data", "mask"}
        data = f["data"]
        env_args = json.loads(data.attrs["env_args"])
        assert env_args["env_name"] == "multi" and env_args["type"] == "metaworld"
        assert env_args["env_kwargs"]["cameras"] == ["corner", "gripperPOV"]
        assert env_args["env_kwargs"]["image_size"] == 64
        assert sorted(data) == ["demo_0", "demo_1", "demo_2", "demo_3"]
        total = 0
        for name in data:
            demo = data[name]
            t = int(demo.attrs["num_samples"])
            total += t
            assert demo.attrs["success"] and demo.attrs["task"] in TASKS
            assert demo.attrs["instruction"] == METAWORLD_INSTRUCTIONS[demo.attrs["task"]]
            assert 0 <= demo.attrs["seed"] < SPLIT_SPAN  # a training layout
            assert set(demo) == {"actions", "obs", "next_obs", "states", "rewards", "dones"}
            assert (
                set(demo["obs"])
                == set(demo["next_obs"])
                == {"corner_image", "gripperPOV_image", "robot0_proprio"}
            )
            for key in demo["obs"]:
                obs, nxt = demo["obs"][key], demo["next_obs"][key]
                assert (
                    nxt.shape == obs.shape and nxt.dtype == obs.dtype and nxt.compression == obs.compression
                )
                np.testing.assert_array_equal(nxt[:-1], obs[1:])  # next_obs[t] == obs[t + 1]
            assert demo["actions"].shape == (t, 4) and demo["actions"].dtype == np.float32
            assert np.abs(demo["actions"][:]).max() <= 1.0
            for cam in ("corner", "gripperPOV"):
                img = demo["obs"][f"{cam}_image"]
                assert img.shape == (t, 64, 64, 3) and img.dtype == np.uint8
            assert (
                demo["obs/robot0_proprio"].shape == (t, 4) and demo["obs/robot0_proprio"].dtype == np.float32
            )
            assert demo["states"].dtype == np.float64 and demo["states"].shape[0] == t
            assert demo["rewards"].shape == (t,) and demo["dones"].shape == (t,) and demo["dones"][-1] == 1
            # stopped steps_after_success (3) steps after the first success
            assert t == int(demo.attrs["first_success_step"]) + 3 + 1
        assert data.attrs["total"] == total
        assert [n.decode() for n in f["mask/handle-press-v3"][:]] == ["demo_0", "demo_1"]
        assert [n.decode() for n in f["mask/coffee-button-v3"][:]] == ["demo_2", "demo_3"]
        assert len(f["mask/train"]) == 4
        # robomimic convention: obs_t is the observation *before* action_t
        demo = data["demo_2"]
        env = MetaWorldEnv(EnvConfig("coffee-button-v3", image_size=64, max_steps=120))
        obs, _ = env.reset(options={"episode": int(demo.attrs["attempt"])})
        np.testing.assert_array_equal(obs["images"]["corner"], demo["obs/corner_image"][0])
        np.testing.assert_array_equal(obs["state"], demo["obs/robot0_proprio"][0])
        np.testing.assert_array_equal(env.sim_state(), demo["states"][0])
        obs, *_ = env.step(demo["actions"][0])
        np.testing.assert_array_equal(obs["state"], demo["obs/robot0_proprio"][1])
        for action in demo["actions"][1:]:
            obs, *_ = env.step(action)
        # the last next_obs is the observation after the final action (robomimic's dataset_states_to_obs)
        np.testing.assert_array_equal(obs["state"], demo["next_obs/robot0_proprio"][-1])
        np.testing.assert_array_equal(obs["images"]["corner"], demo["next_obs/corner_image"][-1])
        env.close()


def test_resume_extends_and_repairs_without_duplicates(tmp_path):
    first = generate_demos(_config(tmp_path, episodes=1), progress=False)
    assert all(s["new_attempts"] == 1 for s in first["tasks"].values())
    config = _config(tmp_path, episodes=2)
    second = generate_demos(config, progress=False)
    assert all(s["new_attempts"] == 1 for s in second["tasks"].values())  # attempt 0 reused
    seeds = _demo_seeds(config.out)
    assert len(seeds) == len(set(seeds)) == 4

    # An interruption: one shard lost, one write caught before its rename.
    lost = shard_path(config.shard_dir, TASKS[1], 1)
    lost.unlink()
    (lost.parent / "attempt_000001.hdf5.tmp12345").write_bytes(b"half a file")
    with h5py.File(config.out, "r") as f:
        before = {d: f["data"][d]["actions"][:] for d in f["data"]}
    (tmp_path / "demos.hdf5").unlink()
    third = generate_demos(config, progress=False)
    assert third["tasks"][TASKS[1]]["new_attempts"] == 1 and third["tasks"][TASKS[0]]["new_attempts"] == 0
    assert _demo_seeds(config.out) == seeds
    with h5py.File(config.out, "r") as f:
        for d, actions in before.items():
            np.testing.assert_array_equal(f["data"][d]["actions"][:], actions)  # deterministic redo
        with_next = {d: f["data"][d]["obs/corner_image"][:] for d in f["data"]}

    # --no-next-obs changes no episode: the same shards are reused, only next_obs is left out
    (tmp_path / "demos.hdf5").unlink()
    lean = generate_demos(dataclasses.replace(config, next_obs=False), progress=False)
    assert all(s["new_attempts"] == 0 for s in lean["tasks"].values())
    with h5py.File(config.out, "r") as f:
        for d, frames in with_next.items():
            assert set(f["data"][d]) == {"actions", "obs", "states", "rewards", "dones"}
            np.testing.assert_array_equal(f["data"][d]["obs/corner_image"][:], frames)


def test_shards_of_an_older_format_are_refused(tmp_path):
    config = _config(tmp_path, episodes=1)
    config.shard_dir.mkdir(parents=True)
    manifest = {name: getattr(config, name) for name in EPISODE_FIELDS} | {"format": 1}
    (config.shard_dir / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match=r"shards of format 1, written by an older robot-dift .* delete"):
        generate_demos(config, progress=False)


def test_no_next_obs_flag(tmp_path):
    import argparse

    parser = argparse.ArgumentParser()
    register_cli(parser.add_subparsers())
    args = ["demos", "--tasks", TASKS[0], "--episodes", "1", "--out", str(tmp_path / "x.hdf5")]
    assert parser.parse_args(args).next_obs is True
    assert parser.parse_args([*args, "--no-next-obs"]).next_obs is False


def test_resume_with_other_settings_is_refused(tmp_path):
    generate_demos(_config(tmp_path, episodes=1), progress=False)
    (tmp_path / "demos.hdf5").unlink()
    with pytest.raises(ValueError, match="image_size: on disk 64 vs now 96"):
        generate_demos(_config(tmp_path, episodes=1, image_size=96), progress=False)


def test_existing_output_is_not_overwritten(tmp_path):
    generate_demos(_config(tmp_path, episodes=1, keep_shards=False), progress=False)
    with pytest.raises(FileExistsError, match="already exists"):
        generate_demos(_config(tmp_path, episodes=1, keep_shards=False), progress=False)


def test_demo_config_and_cli_reject_bad_values(tmp_path, capsys):
    with pytest.raises(ValueError, match="only for MetaWorld"):
        DemoConfig(tasks=("robocasa/OpenDrawer",), episodes=1, out=str(tmp_path / "x.hdf5"))
    with pytest.raises(ValueError, match=r"\.hdf5"):
        DemoConfig(tasks=TASKS, episodes=1, out=str(tmp_path / "x.zip"))
    assert (
        main(["demos", "--tasks", "handle-pres-v3", "--episodes", "1", "--out", str(tmp_path / "x.hdf5")])
        == 2
    )
    assert "Did you mean 'handle-press-v3'" in capsys.readouterr().err
    assert (
        main(
            [
                "demos",
                "--suite",
                "mw-24",
                "--cameras",
                "corner,wrist",
                "--episodes",
                "1",
                "--out",
                str(tmp_path / "x.hdf5"),
            ]
        )
        == 2
    )
    assert "unknown camera 'wrist'" in capsys.readouterr().err


@pytest.mark.slow
def test_two_workers_give_the_same_file_as_one(tmp_path):
    one = _config(tmp_path / "a", episodes=2)
    two = _config(tmp_path / "b", episodes=2, workers=2)
    for c in (one, two):
        c.shard_dir.parent.mkdir(parents=True)
        generate_demos(c, progress=False)
    assert _demo_seeds(one.out) == _demo_seeds(two.out)
