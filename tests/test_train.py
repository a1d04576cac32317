"""Training loop: resume equals uninterrupted, multi-process equals single-process, exports load."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from robot_dift.data.base import Episode
from robot_dift.data.hdf5 import write_robomimic_hdf5
from robot_dift.distill.manifold import DistillConfig
from robot_dift.train.loop import TrainConfig, global_batch_indices, keyed_randn, train


@pytest.fixture(scope="module")
def demo_file(tmp_path_factory):
    rng = np.random.default_rng(0)
    path = tmp_path_factory.mktemp("data") / "demos.hdf5"
    eps = []
    for i in range(3):
        t = 18 + i
        eps.append(
            Episode(
                actions=rng.uniform(-1, 1, (t, 4)).astype(np.float32),
                images={c: rng.integers(0, 256, (t, 32, 32, 3), dtype=np.uint8) for c in ("corner", "wrist")},
                instruction=["press the button", "open the drawer", "press the button"][i],
                state=rng.normal(size=(t, 4)).astype(np.float32),
            )
        )
    write_robomimic_hdf5(
        path,
        eps,
        env_args={"env_name": "synthetic", "type": "test", "env_kwargs": {"cameras": ["corner", "wrist"]}},
    )
    return str(path)


def _cfg(demo_file, out, **kw):
    base = dict(
        stage="stage1",
        data=(demo_file,),
        out=str(out),
        steps=4,
        batch_size=4,
        save_every=2,
        log_every=1,
        tracker="none",
        distill=DistillConfig(maps=("us3", "us6", "us8"), head_cond_dim=32, head_blocks=1),
    )
    base.update(kw)
    return TrainConfig(**base)


def _model_state(out: Path) -> dict[str, torch.Tensor]:
    ckpt = sorted((out / "checkpoints").glob("step_*"))[-1]
    return load_file(str(ckpt / "model.safetensors"))


def test_data_order_and_keyed_noise_are_pure_functions():
    a = global_batch_indices(7, 50, 16, seed=3)
    assert np.array_equal(a, global_batch_indices(7, 50, 16, seed=3))
    assert len(set(global_batch_indices(0, 50, 50, seed=3).tolist())) == 50  # an epoch is a permutation
    assert torch.equal(keyed_randn((3,), 0, 5, [4, 9], 0)[1], keyed_randn((3,), 0, 5, [9], 0)[0])


def test_resume_matches_uninterrupted(demo_file, tmp_path):
    full = train(_cfg(demo_file, tmp_path / "full"), progress=False)
    assert full["steps"] == 4 and full["skipped_steps"] == 0 and full["feature_cache"] == "latents"
    train(
        _cfg(demo_file, tmp_path / "split", steps=4, time_budget_s=0.0), progress=False
    )  # stops after step 1
    with pytest.raises(FileExistsError, match="--resume"):
        train(_cfg(demo_file, tmp_path / "split"), progress=False)
    resumed = train(_cfg(demo_file, tmp_path / "split"), resume=True, progress=False)
    assert resumed["steps"] == 4 and resumed["steps_run"] == 3
    a, b = _model_state(tmp_path / "full"), _model_state(tmp_path / "split")
    assert set(a) == set(b)
    for k in a:
        assert torch.equal(a[k], b[k]), k
    ema_a = torch.load(
        sorted((tmp_path / "full" / "checkpoints").glob("step_*"))[-1] / "custom_checkpoint_1.pkl",
        weights_only=False,
    )
    ema_b = torch.load(
        sorted((tmp_path / "split" / "checkpoints").glob("step_*"))[-1] / "custom_checkpoint_1.pkl",
        weights_only=False,
    )
    assert ema_a["optimization_step"] == ema_b["optimization_step"] == 4
    assert all(torch.equal(x, y) for x, y in zip(ema_a["shadow_params"], ema_b["shadow_params"], strict=True))
    # the run logged the alignment terms, raw cosines, lambda(t) and the learning rate
    rows = [json.loads(line) for line in (tmp_path / "full" / "metrics.jsonl").read_text().splitlines()]
    assert {"align/us3", "raw_cos/us8", "lambda", "lr", "loss/policy"} <= set(rows[0])
    # Eq. 4 on the absolute step clock: T = 4, T_decay = 2; the row of optimiser step t+1 logs lambda(t)
    assert [r["lambda"] for r in rows] == pytest.approx([0.1, 0.001 + 0.099 * 0.5, 0.001, 0.001])
    # the deployable exports exist and carry no Teacher / heads
    for name in ("backbone", "backbone_ema"):
        names = load_file(str(tmp_path / "full" / name / "robot_dift_backbone.safetensors"))
        assert not any(k.startswith(("teacher", "heads", "distill")) for k in names)


@pytest.fixture(scope="module")
def stage1_export(demo_file, tmp_path_factory) -> Path:
    """The backbone_ema export of a 1-step Stage I (read-only for the tests that use it)."""
    out = tmp_path_factory.mktemp("stage1") / "s1"
    train(_cfg(demo_file, out, steps=1, save_every=1), progress=False)
    return out / "backbone_ema"


def test_stage2_trains_frozen_backbone_and_exports_policy(demo_file, stage1_export, tmp_path):
    summary = train(
        _cfg(
            demo_file,
            tmp_path / "s2",
            stage="stage2",
            backbone_dir=str(stage1_export),
            steps=2,
        ),
        progress=False,
    )
    assert summary["feature_cache"] == "student_maps"
    from robot_dift.policy import load_policy

    policy = load_policy(summary["policy"])
    s1 = load_file(str(stage1_export / "unet" / "diffusion_pytorch_model.safetensors"))
    for k, v in policy.backbone.student.unet.state_dict().items():
        assert torch.equal(v, s1[k]), k  # the Student did not move in Stage II
    assert policy.camera_names == ("corner", "wrist")


def test_stage2_with_other_fpn_maps_and_readout_rope(demo_file, stage1_export, tmp_path):
    backbone = str(stage1_export)
    with pytest.raises(ValueError, match="fresh-fpn"):
        _cfg(demo_file, tmp_path / "x", stage="stage2", backbone_dir=backbone, fpn_maps=("us8", "us10"))
    with pytest.raises(ValueError, match="us11"):
        _cfg(demo_file, tmp_path / "x", fpn_maps=("us8", "us11"))
    summary = train(
        _cfg(
            demo_file,
            tmp_path / "s2",
            stage="stage2",
            backbone_dir=backbone,
            init_fpn_from_backbone=False,
            fpn_maps=("us8", "us10"),
            readout_rope="keys_values",
            steps=1,
        ),
        progress=False,
    )
    from robot_dift.policy import load_policy

    policy = load_policy(summary["policy"])
    assert policy.fpn.config.maps == ("us8", "us10") and policy.readout.config.rope == "keys_values"
    assert set(policy.fpn.laterals) == {"us8", "us10"}


def test_stage2_keeps_the_stage1_fpn_maps(demo_file, tmp_path):
    train(_cfg(demo_file, tmp_path / "s1", steps=1, save_every=1, fpn_maps=("us8", "us10")), progress=False)
    summary = train(
        _cfg(
            demo_file,
            tmp_path / "s2",
            stage="stage2",
            backbone_dir=str(tmp_path / "s1" / "backbone_ema"),
            steps=1,
        ),
        progress=False,
    )
    from robot_dift.policy import load_policy

    assert load_policy(summary["policy"]).fpn.config.maps == ("us8", "us10")


def test_config_errors(demo_file, tmp_path):
    with pytest.raises(ValueError, match="backbone"):
        TrainConfig(stage="stage2", data=(demo_file,), out=str(tmp_path))
    with pytest.raises(ValueError, match="stage1 adapts"):
        TrainConfig(stage="stage1", data=(demo_file,), out=str(tmp_path), encoder="dp_resnet")
    with pytest.raises(ValueError, match="divisible"):
        train(_cfg(demo_file, tmp_path / "x", batch_size=5, grad_accum=2), progress=False)


def _run_cli(args, env=None, nproc=1):
    env = {**os.environ, "OMP_NUM_THREADS": "1", **(env or {})}
    if nproc == 1:
        cmd = [sys.executable, "-m", "robot_dift.cli", *args]
    else:
        cmd = [
            sys.executable,
            "-m",
            "accelerate.commands.launch",
            "--multi_gpu",  # torchrun launcher; the CPU-only loop then forms a gloo group
            "--num_processes",
            str(nproc),
            "--num_machines",
            "1",
            "--mixed_precision",
            "no",
            "--dynamo_backend",
            "no",
            "-m",
            "robot_dift.cli",
            *args,
        ]
    res = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    return res


def test_two_processes_match_one_with_the_same_global_batch(demo_file, tmp_path):
    common = [
        "train",
        "stage2",
        "--encoder",
        "dp_resnet",
        "--resnet-width",
        "8",
        "--data",
        demo_file,
        "--steps",
        "1",
        "--batch-size",
        "4",
        "--save-every",
        "1",
        "--tracker",
        "none",
        "--quiet",
    ]
    _run_cli([*common, "--out", str(tmp_path / "one"), "--grad-accum", "2"])
    _run_cli([*common, "--out", str(tmp_path / "two")], nproc=2)
    a, b = _model_state(tmp_path / "one"), _model_state(tmp_path / "two")
    assert set(a) == set(b)
    # the same update up to float reduction order (amplified by Adam's g / sqrt(v) at step 1): every
    # element within a tenth of one Adam step (lr 1e-4); a wrong batch split moves most by ~lr
    for k in a:
        assert torch.allclose(a[k], b[k], atol=1e-5, rtol=0), (k, float((a[k] - b[k]).abs().max()))
    differing = sum(int(((a[k] - b[k]).abs() > 1e-6).sum()) for k in a)
    assert differing < 1e-4 * sum(v.numel() for v in a.values())
    summary = json.loads((tmp_path / "two" / "train_summary.json").read_text())
    assert summary["num_processes"] == 2


def test_non_finite_steps_are_skipped_and_counted(demo_file, tmp_path, monkeypatch):
    from robot_dift.train import loop

    real_forward = loop.TrainModule.forward

    def forward(self, batch, step, sample_ids):
        loss, logs = real_forward(self, batch, step, sample_ids)
        return (loss * float("nan") if step == 1 else loss), logs

    monkeypatch.setattr(loop.TrainModule, "forward", forward)
    cfg = _cfg(
        demo_file,
        tmp_path / "nan",
        stage="stage2",
        encoder="dp_resnet",
        resnet_width=8,
        steps=3,
        save_every=1,
        keep_checkpoints=3,
    )
    summary = train(cfg, progress=False)
    assert summary["steps"] == 3 and summary["skipped_steps"] == 1
    states = [
        load_file(str(p / "model.safetensors"))
        for p in sorted((tmp_path / "nan" / "checkpoints").glob("step_*"))
    ]
    step1, step2, step3 = states
    assert all(torch.equal(step1[k], step2[k]) for k in step1)  # the NaN step changed nothing
    assert all(torch.isfinite(v).all() for v in step3.values())
    assert any(not torch.equal(step2[k], step3[k]) for k in step2)  # the next finite step trained


def test_train_speed_bench_writes_every_row_and_ratio(demo_file, stage1_export, tmp_path):
    from robot_dift.bench.train_speed import main

    out = tmp_path / "bench" / "train_speed.json"
    argv = ["--data", demo_file, "--backbone", str(stage1_export), "--size", "32"]
    assert main([*argv, "--steps", "1", "--warmup", "0", "--noise-samples", "2", "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    rows = result["rows"]
    assert set(rows) == {"stage1/latents", "stage1/none", "stage2/student_maps", "stage2/none", "reference"}
    assert [rows[k]["feature_cache"] for k in rows] == ["latents", "none", "student_maps", "none", "none"]
    assert all(r["samples_per_s"] > 0 and r["noise_samples_per_obs"] == 2 for r in rows.values())
    assert rows["stage2/student_maps"]["trainable_params"] == rows["stage2/none"]["trainable_params"]
    assert result["ratios"]["stage1_cache_vs_no_cache"] > 0
    assert "stage1/latents" in out.with_suffix(".md").read_text()
