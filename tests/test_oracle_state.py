"""The `oracle-state` reference arm: the simulator's object poses after the proprioception as the policy's
state, `blind`'s constant token, no frame rendered. The demos record the env's object state at every
step, the policy follows it and ignores its images, evaluation renders nothing for it (and does for a
vision arm), and a grid with the arm gives it the same episodes recorded with the object state."""

from __future__ import annotations

import dataclasses

import h5py
import numpy as np
import pytest
import torch
from helpers import tiny_obs, tiny_policy

from robot_dift.constants import OBS_IMAGES, OBS_STATE
from robot_dift.data import DatasetFormatError, open_dataset_with_state
from robot_dift.encoders import get_spec
from robot_dift.eval.rollout import evaluate
from robot_dift.grid.plan import GridPlan
from robot_dift.grid.spec import load_spec, parse_spec
from robot_dift.policy.history import ObservationHistory
from robot_dift.sim.base import EnvConfig
from robot_dift.sim.demos import DemoConfig, generate_demos
from robot_dift.sim.metaworld_env import OBJECT_STATE_DIM, MetaWorldEnv
from robot_dift.sim.render import CameraRenderer

TASK = "handle-press-v3"  # one of the experts' shortest episodes (~30-40 steps)
DS = 4 + OBJECT_STATE_DIM  # the oracle's state: proprioception, then the objects' poses


def _demos(tmp_path, name, **kw):
    config = DemoConfig(
        tasks=(TASK,), episodes=1, out=str(tmp_path / f"{name}.hdf5"), image_size=16, max_steps=120,
        steps_after_success=3, **kw,
    )  # fmt: skip
    generate_demos(config, progress=False)
    return config.out


def test_demos_record_the_envs_object_state_at_every_step(tmp_path):
    plain, oracle = _demos(tmp_path, "plain"), _demos(tmp_path, "oracle", extra_obs=("object_state",))
    with h5py.File(oracle, "r") as f, h5py.File(plain, "r") as g:
        demo, other = f["data/demo_0"], g["data/demo_0"]
        objects = demo["obs/object_state"][()]  # (T, 14)
        actions, states = demo["actions"][()], demo["states"][()]
        assert objects.dtype == np.float32 and objects.shape == (len(actions), OBJECT_STATE_DIM)
        # the same episode as the demos without it (same layout, expert, physics), plus the object state
        assert np.array_equal(actions, other["actions"][()]) and np.array_equal(states, other["states"][()])
        assert "object_state" not in other["obs"] and "object_state" not in g["data"].attrs["env_args"]
        assert np.array_equal(demo["next_obs/object_state"][:-1], objects[1:])
        attempt = int(demo.attrs["attempt"])
    # replayed in a fresh env as recorded (rendering: its mj_forward moves the physics by ~1e-15 a step):
    # each step's object state is the env's, MetaWorld's obs[4:18] after a step
    env = MetaWorldEnv(EnvConfig(TASK, image_size=16, max_steps=120))
    obs, _ = env.reset(options={"episode": attempt})
    for t, action in enumerate(actions):
        assert np.array_equal(objects[t], obs["object_state"]), t
        assert np.array_equal(states[t], env.sim_state()), t
        if t:
            assert np.array_equal(objects[t], env.full_observation[4:18].astype(np.float32)), t
        obs, *_ = env.step(action)
    env.close()
    assert np.abs(objects[:, :3]).sum() > 0  # the handle's position is in it, not padding
    # the reader puts it after the proprioception; a file without it says how to record it
    reader = open_dataset_with_state(oracle, ("object_state",))
    assert reader.state_dim == DS
    with h5py.File(oracle, "r") as f:
        proprio = f["data/demo_0/obs/robot0_proprio"][()]
    assert np.array_equal(reader.read_state(0), np.concatenate([proprio, objects], axis=1))
    with pytest.raises(DatasetFormatError, match="--extra-obs object_state"):
        open_dataset_with_state(plain, ("object_state",))
    with pytest.raises(ValueError, match="extra_obs=\\('goal',\\)"):
        DemoConfig(tasks=(TASK,), episodes=1, out=str(tmp_path / "x.hdf5"), extra_obs=("goal",))


def test_object_state_at_reset_is_the_new_layouts_whatever_ran_before():
    # MetaWorld's own reset observation can hold the previous layout's objects (faucet-open places its
    # faucet after its last mj_forward); the env's object state is read after one
    def env():
        return MetaWorldEnv(EnvConfig("faucet-open-v3", image_size=16, render_images=False))

    used, fresh = env(), env()
    used.reset(options={"episode": 0})
    a, _ = used.reset(options={"episode": 1})
    b, _ = fresh.reset(options={"episode": 1})
    assert np.array_equal(a["object_state"], b["object_state"])  # whatever ran before
    # MetaWorld's own reset observation is off by centimetres here (the faucet is placed after it) ...
    assert not np.allclose(used.full_observation[4:18], a["object_state"], atol=1e-2)
    moved, *_ = used.step(np.zeros(4, np.float32))
    # ... while the env's object state is where the faucet is: a zero action leaves it there, and a step's
    # MetaWorld observation (read after mj_forward) says the same
    assert np.array_equal(moved["object_state"], a["object_state"])
    assert np.array_equal(moved["object_state"], used.full_observation[4:18].astype(np.float32))
    space = used.observation_space  # (render off: no images, so the object state and the state alone)
    assert space["object_state"].contains(moved["object_state"]) and space["state"].contains(moved["state"])
    used.close()
    fresh.close()


def _actions(policy, obs):
    return policy.predict_action_chunk(obs, generator=torch.Generator().manual_seed(3))  # (B, Ta, Da)


def test_oracle_actions_follow_the_object_state_and_ignore_the_images():
    spec = get_spec("oracle-state")
    assert spec.state_obs == ("object_state",) and not spec.uses_frames
    assert get_spec("blind").uses_frames and not get_spec("blind").state_obs
    policy = tiny_policy("oracle-state", "s2fpn", use_state=True, state_dim=DS).eval()
    assert policy.state_obs == ("object_state",) and policy.uses_frames is False
    obs = tiny_obs(b=2, seed=0)
    obs[OBS_STATE] = torch.rand(2, 2, DS, generator=torch.Generator().manual_seed(0))
    noise = {**obs, OBS_IMAGES: torch.randint(0, 256, obs[OBS_IMAGES].shape, dtype=torch.uint8)}
    a = _actions(policy, obs)
    assert torch.equal(a, _actions(policy, noise))
    moved = obs[OBS_STATE].clone()
    moved[..., 4:] += 0.5  # the objects only; the hand stays
    assert not torch.equal(a, _actions(policy, {**obs, OBS_STATE: moved}))


def _count_renders(monkeypatch) -> dict[str, int]:
    counts = {"renderers": 0, "frames": 0}
    init, render = CameraRenderer.__init__, CameraRenderer.render

    def counted_init(self, *args, **kwargs):
        counts["renderers"] += 1
        init(self, *args, **kwargs)

    def counted_render(self, *args, **kwargs):
        counts["frames"] += 1
        return render(self, *args, **kwargs)

    monkeypatch.setattr(CameraRenderer, "__init__", counted_init)
    monkeypatch.setattr(CameraRenderer, "render", counted_render)
    return counts


def test_oracle_evaluation_renders_no_frame_and_gives_the_envs_object_state(tmp_path, monkeypatch):
    counts = _count_renders(monkeypatch)
    seen, given = [], []
    observation, append = MetaWorldEnv._observation, ObservationHistory.append

    def spy_observation(self):
        obs = observation(self)
        seen.append(np.concatenate([obs["state"], obs["object_state"]]))
        return obs

    def spy_append(self, images, state=None, env_state=None):
        given.append(np.asarray(state))
        return append(self, images, state, env_state)

    monkeypatch.setattr(MetaWorldEnv, "_observation", spy_observation)
    monkeypatch.setattr(ObservationHistory, "append", spy_append)
    oracle = tiny_policy("oracle-state", "s2fpn", use_state=True, state_dim=DS)
    run = dict(episodes=1, max_steps=12, batch_episodes=1, progress=False)
    result = evaluate(lambda: oracle, [TASK], out_dir=tmp_path / "oracle", **run)
    assert result["tasks"][TASK]["episodes"] == 1
    assert counts == {"renderers": 0, "frames": 0}  # simulator state only
    assert len(given) >= 2 and all(s.shape == (DS,) for s in given)
    assert np.array_equal(given[0], seen[0])  # the reset's proprioception + object state
    assert all(any(np.array_equal(s, o) for o in seen) for s in given)
    # the control: the same counter sees a vision arm's frames (blind declares it reads them)
    blind = tiny_policy("blind", "s2fpn", use_state=True, state_dim=4)
    evaluate(lambda: blind, [TASK], out_dir=tmp_path / "blind", **run)
    assert counts["renderers"] > 0 and counts["frames"] > 0


def test_a_grid_gives_the_oracle_arm_the_same_episodes_recorded_with_object_state(tmp_path):
    spec = load_spec("cpu-calibrate")
    plan = GridPlan(spec, tmp_path)
    without = GridPlan(
        dataclasses.replace(spec, arms=tuple(a for a in spec.arms if a.name != "oracle-state")), tmp_path
    )
    assert set(without.jobs) < set(plan.jobs)  # every other job keeps its name
    trains = {j.params["encoder"]: j for j in plan.jobs.values() if j.kind == "train" and "/seed0" in j.name}
    oracle, blind = trains["oracle-state"], trains["blind"]
    (o_demos,) = [d for d in oracle.deps if d.startswith("demos/")]
    (b_demos,) = [d for d in blind.deps if d.startswith("demos/target-")]
    assert o_demos != b_demos and b_demos in without.jobs and o_demos not in without.jobs
    o_params, b_params = plan.jobs[o_demos].params, plan.jobs[b_demos].params
    assert o_params["extra_obs"] == ("object_state",) and b_params["extra_obs"] == ()
    same = {k: v for k, v in o_params.items() if k not in ("out", "extra_obs")}
    assert same == {k: v for k, v in b_params.items() if k not in ("out", "extra_obs")}
    assert tuple(oracle.params["data"]) == (o_params["out"],) and tuple(blind.params["data"]) == (
        b_params["out"],
    )
    assert {t.name for t in spec.targets} >= {"floor-to-ceiling"}
    # the arm's state needs the proprioception on: refused before any work
    data = {
        "name": "x",
        "tasks": {"target": [TASK]},
        "data": {"use_state": False},
        "arms": [{"name": "o", "encoder": "oracle-state"}],
    }
    with pytest.raises(ValueError, match="use_state"):
        GridPlan(parse_spec(data), tmp_path / "x")
