"""Every registry encoder through the whole path a user takes: build, 3 Stage II steps, export, reload
(same seed, same actions), one closed-loop evaluation episode, one request through `serve`."""

import functools

import numpy as np
import pytest
import torch
from helpers import tiny_policy

from robot_dift.encoders import ENCODERS
from robot_dift.policy import load_policy
from robot_dift.presets import resolve_train
from robot_dift.train.stages import TrainJob

CAMS = ("corner", "gripperPOV")


def _write_demos(path, seed: int, with_state: bool = False) -> str:
    """Two synthetic 18-step demos at 32 px; `with_state`: the proprioception (obs/robot0_proprio, 4) and
    the object poses MetaWorld's env gives (obs/object_state, 14) too."""
    import h5py

    from robot_dift.data.base import Episode
    from robot_dift.data.hdf5 import write_robomimic_hdf5

    rng = np.random.default_rng(seed)
    eps = [
        Episode(
            actions=rng.uniform(-1, 1, (18, 4)).astype(np.float32),
            images={c: rng.integers(0, 256, (18, 32, 32, 3), dtype=np.uint8) for c in CAMS},
            instruction="pull the handle down",
            state=rng.uniform(-1, 1, (18, 4)).astype(np.float32) if with_state else None,
        )
        for _ in range(2)
    ]
    write_robomimic_hdf5(path, eps, env_args={"env_name": "synthetic", "type": "test", "env_kwargs": {}})
    if with_state:
        with h5py.File(path, "a") as f:
            for demo in f["data"].values():
                demo["obs"].create_dataset(
                    "object_state", data=rng.uniform(-1, 1, (18, 14)).astype(np.float32)
                )
    return str(path)


@pytest.fixture(scope="module")
def demo_file(tmp_path_factory):
    return _write_demos(tmp_path_factory.mktemp("pipeline") / "demos.hdf5", seed=0)


@pytest.fixture(scope="module")
def state_demo_file(tmp_path_factory):
    """For an encoder that reaches the policy through its state (`EncoderSpec.state_obs`: oracle-state)."""
    return _write_demos(tmp_path_factory.mktemp("pipeline_state") / "demos.hdf5", seed=2, with_state=True)


@pytest.fixture(scope="module")
def exports(tmp_path_factory):
    """Stage I exports for the encoders that Stage II only takes after Stage I."""
    root = tmp_path_factory.mktemp("exports")
    tiny_policy("robot-dift", camera_names=CAMS).save_encoder_export(root / "robot-dift")
    tiny_policy("robot-dino", camera_names=CAMS).save_encoder_export(root / "robot-dino")
    tiny_policy("robot-dift-s", camera_names=CAMS).save_encoder_export(root / "robot-dift-s")
    assert {n for n, s in ENCODERS.items() if s.stage1} <= {
        p.name for p in root.iterdir()
    }  # one per Stage I encoder
    return root


def _source(name, exports, monkeypatch):
    if ENCODERS[name].requires:  # VGGT / FastVGGT: the authors' package is not installable here
        from test_encoders_vggt import FakeAggregator, FakeFastAggregator, _install

        _install(monkeypatch, FakeFastAggregator if name == "fastvggt" else FakeAggregator)
    if ENCODERS[name].stage1:
        return str(exports / name)
    return None


@pytest.mark.parametrize("name", sorted(ENCODERS))
def test_every_encoder_trains_exports_reloads_evaluates_and_serves(
    name, demo_file, state_demo_file, exports, tmp_path, monkeypatch
):
    from robot_dift.eval.rollout import evaluate
    from robot_dift.serve.client import PolicyClient
    from robot_dift.serve.server import ServerConfig, serve_in_background

    readout = "native" if name == "resnet18-gn" else "s2fpn"
    state_obs = ENCODERS[name].state_obs  # oracle-state: the object poses after the proprioception
    cfg = resolve_train(
        "stage2",
        "tiny",
        data=(state_demo_file if state_obs else demo_file,),
        out=str(tmp_path / "run"),
        encoder=name,
        encoder_source=_source(name, exports, monkeypatch),
        readout_kind=readout,
        overrides={
            "run.steps": 3,
            "optim.batch_size": 2,
            "run.tracker": "none",
            "policy.head.num_inference_steps": 2,
            **({"policy.use_state": True} if state_obs else {}),
        },
    )
    job = TrainJob(cfg, progress=False)
    summary = job.run()
    assert summary["steps"] == 3 and summary["skipped_steps"] == 0
    trained = job.accelerator.unwrap_model(job.module).policy.eval()  # the raw weights (policy_raw)
    frozen = cfg.policy.freeze_encoder
    assert frozen == (ENCODERS[name].stage2 == "frozen")
    if frozen:
        assert not any(p.requires_grad for p in trained.encoder.parameters())  # no gradient, no step
    # reload: the same seed gives the same actions
    rng = np.random.default_rng(1)
    obs = {
        "observation.images": torch.from_numpy(rng.integers(0, 256, (1, 2, 2, 3, 64, 64), dtype=np.uint8)),
        "task": ["pull the handle down"],
    }
    if state_obs:
        assert trained.state_dim == 4 + 14  # the proprioception, then the objects' poses
        obs["observation.state"] = torch.from_numpy(rng.uniform(-1, 1, (1, 2, 18)).astype(np.float32))
    with torch.inference_mode():
        want = trained.predict_action_chunk(obs, torch.Generator().manual_seed(3))
    reloaded = load_policy(summary["policy_raw"])
    with torch.inference_mode():
        got = reloaded.predict_action_chunk(obs, torch.Generator().manual_seed(3))
    torch.testing.assert_close(got, want, atol=1e-6, rtol=1e-6)
    # one closed-loop evaluation episode on the exported (EMA) policy
    result = evaluate(
        functools.partial(load_policy, summary["policy"]),
        ["handle-press-v3"],
        episodes=1,
        out_dir=tmp_path / "eval",
        max_steps=8,
        progress=False,
    )
    assert result["episodes_found"] == 1
    # one request through the server
    with serve_in_background(load_policy(summary["policy"]), config=ServerConfig(seed=0)) as srv:
        with PolicyClient(port=srv.port) as client:
            meta = client.get_server_metadata()
            s = meta["image_size"]
            request = {
                "images": {c: np.zeros((s, s, 3), np.uint8) for c in meta["camera_names"]},
                "prompt": "pull",
            }
            if meta["use_state"]:
                request["state"] = np.zeros(meta["state_dim"], np.float32)
            reply = client.infer(request)
    assert reply["actions"].shape == (meta["actions_length"], 4) and np.isfinite(reply["actions"]).all()
