"""Training: resume equals uninterrupted, multi-process equals single-process, exports load, resume traces."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from robot_dift.config import load_config
from robot_dift.data.base import Episode
from robot_dift.data.hdf5 import write_robomimic_hdf5
from robot_dift.policy import load_policy
from robot_dift.presets import resolve_train
from robot_dift.rng import KeyedRandom
from robot_dift.train.config import TrainConfig
from robot_dift.train.stages import global_batch_indices, train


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


RUN = {"run.steps": 4, "optim.batch_size": 4, "run.save_every": 2, "run.log_every": 1, "run.tracker": "none"}


def _cfg(demo_file, out, stage="stage1", overrides=None, **kw) -> TrainConfig:
    overrides = {**RUN, **(overrides or {})}
    if stage == "stage1":
        overrides.setdefault("distill.maps", ("us3", "us6", "us8"))
    return resolve_train(stage, "tiny", data=(demo_file,), out=str(out), overrides=overrides, **kw)


def _model_state(out: Path) -> dict[str, torch.Tensor]:
    ckpt = sorted((out / "checkpoints").glob("step_*"))[-1]
    return load_file(str(ckpt / "model.safetensors"))


def test_data_order_and_keyed_noise_are_pure_functions():
    a = global_batch_indices(7, 50, 16, seed=3)
    assert np.array_equal(a, global_batch_indices(7, 50, 16, seed=3))
    assert len(set(global_batch_indices(0, 50, 50, seed=3).tolist())) == 50  # an epoch is a permutation
    assert torch.equal(KeyedRandom(0, 5, [4, 9]).randn((3,), 0)[1], KeyedRandom(0, 5, [9]).randn((3,), 0)[0])
    assert torch.equal(
        KeyedRandom(0, 5, [2]).expand(3).randint(0, 99, 1), KeyedRandom(0, 5, [6, 7, 8]).randint(0, 99, 1)
    )


def test_resume_matches_uninterrupted(demo_file, tmp_path):
    full = train(_cfg(demo_file, tmp_path / "full"), progress=False)
    assert full["steps"] == 4 and full["skipped_steps"] == 0 and full["feature_cache"] == "inputs"
    train(_cfg(demo_file, tmp_path / "split", overrides={"run.time_budget_s": 0.0}), progress=False)  # 1 step
    with pytest.raises(FileExistsError, match="--resume"):
        train(_cfg(demo_file, tmp_path / "split"), progress=False)
    resumed = train(_cfg(demo_file, tmp_path / "split"), resume=True, progress=False)
    assert resumed["steps"] == 4 and resumed["steps_run"] == 3 and resumed["total_steps_run"] == 4
    a, b = _model_state(tmp_path / "full"), _model_state(tmp_path / "split")
    assert set(a) == set(b)
    for k in a:
        assert torch.equal(a[k], b[k]), k
    ckpts = [sorted((tmp_path / run / "checkpoints").glob("step_*"))[-1] for run in ("full", "split")]
    ema_a, ema_b = (torch.load(c / "custom_checkpoint_1.pkl", weights_only=False) for c in ckpts)
    assert ema_a["optimization_step"] == ema_b["optimization_step"] == 4
    assert all(torch.equal(x, y) for x, y in zip(ema_a["shadow_params"], ema_b["shadow_params"], strict=True))
    # the run logged the alignment terms, raw cosines, lambda(t) and the learning rate
    rows = [json.loads(line) for line in (tmp_path / "full" / "metrics.jsonl").read_text().splitlines()]
    assert {"align/us3", "raw_cos/us8", "lambda", "lr", "loss/policy"} <= set(rows[0])
    # Eq. 4 on the absolute step clock: T = 4, T_decay = 2; the row of optimiser step t+1 logs lambda(t)
    assert [r["lambda"] for r in rows] == pytest.approx([0.1, 0.001 + 0.099 * 0.5, 0.001, 0.001])
    # the deployable exports exist and carry no Teacher / heads
    for name in ("backbone", "backbone_ema"):
        names = load_file(str(tmp_path / "full" / name / "fpn.safetensors"))
        assert not any(k.startswith(("teacher", "heads", "distill")) for k in names)
        assert not (tmp_path / "full" / name / "teacher").exists()
    # the resolved config is saved next to the run and every checkpoint, and reads back equal
    saved = load_config(TrainConfig, ckpts[0] / "train_config.json")
    assert saved.policy.camera_names == ("corner", "wrist") and saved.policy.action_dim == 4
    assert load_config(TrainConfig, tmp_path / "full" / "train_config.json") == saved


def test_resume_leaves_no_traces(demo_file, tmp_path):
    """Issue 12.5: metrics are not repeated after a resume, stale temporaries go, totals survive."""
    out = tmp_path / "run"
    train(_cfg(demo_file, out, overrides={"run.save_every": 1}), progress=False)
    # simulate a kill after step 4's log line but before more checkpoints: truncate to step 2's
    for ckpt in sorted((out / "checkpoints").glob("step_*"))[-1:]:
        import shutil

        shutil.rmtree(ckpt)
    (out / ".policy_raw.tmp-12345").mkdir()
    (out / "checkpoints" / ".step_00000009.tmp").mkdir()
    summary = train(_cfg(demo_file, out, overrides={"run.save_every": 1}), resume=True, progress=False)
    rows = [json.loads(line)["step"] for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert rows == [1, 2, 3, 4]  # step 4 re-run once, logged once
    assert (
        not (out / ".policy_raw.tmp-12345").exists()
        and not (out / "checkpoints" / ".step_00000009.tmp").exists()
    )
    assert summary["steps_run"] == 1 and summary["total_steps_run"] == 4 and summary["total_train_s"] > 0
    # a resume that only exports keeps the totals
    again = train(_cfg(demo_file, out, overrides={"run.save_every": 1}), resume=True, progress=False)
    stored = json.loads((out / "train_summary.json").read_text())
    assert again["steps_run"] == 0 and stored["total_steps_run"] == 4 and stored["total_samples_per_s"] > 0


@pytest.fixture(scope="module")
def stage1_export(demo_file, tmp_path_factory) -> Path:
    """The backbone_ema export of a 1-step Stage I (read-only for the tests that use it)."""
    out = tmp_path_factory.mktemp("stage1") / "s1"
    train(_cfg(demo_file, out, overrides={"run.steps": 1, "run.save_every": 1}), progress=False)
    return out / "backbone_ema"


def test_stage2_trains_frozen_encoder_and_exports_policy(demo_file, stage1_export, tmp_path):
    cfg = _cfg(demo_file, tmp_path / "s2", "stage2", {"run.steps": 2}, encoder_source=str(stage1_export))
    assert cfg.policy.freeze_encoder and cfg.policy.encoder.name == "robot-dift"
    summary = train(cfg, progress=False)
    assert summary["feature_cache"] == "maps"
    policy = load_policy(summary["policy"])
    s1 = load_file(str(stage1_export / "unet" / "diffusion_pytorch_model.safetensors"))
    for k, v in policy.encoder.student.unet.state_dict().items():
        assert torch.equal(v, s1[k]), k  # the Student did not move in Stage II
    assert policy.camera_names == ("corner", "wrist")


def test_stage2_with_other_fpn_maps_and_readout_rope(demo_file, stage1_export, tmp_path):
    backbone = str(stage1_export)
    with pytest.raises(ValueError, match="fresh-fpn"):
        train(_cfg(demo_file, tmp_path / "x", "stage2", encoder_source=backbone, fpn_maps=("us8", "us10")))
    with pytest.raises(ValueError, match="us11"):
        train(_cfg(demo_file, tmp_path / "y", fpn_maps=("us8", "us11")), progress=False)
    cfg = _cfg(
        demo_file,
        tmp_path / "s2",
        "stage2",
        {"run.steps": 1, "policy.readout.rope": "keys_values"},
        encoder_source=backbone,
        init_fpn_from_export=False,
        fpn_maps=("us8", "us10"),
    )
    policy = load_policy(train(cfg, progress=False)["policy"])
    assert policy.fpn.config.maps == ("us8", "us10") and policy.readout.config.rope == "keys_values"
    assert set(policy.fpn.laterals) == {"us8", "us10"}


def test_stage2_keeps_the_stage1_fpn_maps(demo_file, tmp_path):
    s1 = _cfg(
        demo_file, tmp_path / "s1", overrides={"run.steps": 1, "run.save_every": 1}, fpn_maps=("us8", "us10")
    )
    train(s1, progress=False)
    cfg = _cfg(
        demo_file,
        tmp_path / "s2",
        "stage2",
        {"run.steps": 1},
        encoder_source=str(tmp_path / "s1" / "backbone_ema"),
    )
    assert load_policy(train(cfg, progress=False)["policy"]).fpn.config.maps == ("us8", "us10")


def test_config_errors(demo_file, tmp_path):
    with pytest.raises(ValueError, match="stage1 adapts an encoder against its Teacher"):
        _cfg(demo_file, tmp_path, encoder="resnet18-gn")
    with pytest.raises(ValueError, match="divisible by grad_accum"):
        _cfg(demo_file, tmp_path, overrides={"optim.batch_size": 5, "optim.grad_accum": 2})
    with pytest.raises(ValueError, match="has no field 'optm' \\(did you mean 'optim'\\?\\)"):
        _cfg(demo_file, tmp_path, overrides={"optm.lr": 1.0})
    with pytest.raises(ValueError, match="mixed_precision='fp8'"):
        _cfg(demo_file, tmp_path, overrides={"optim.mixed_precision": "fp8"})


def test_paper_preset_alone_is_the_papers_stage1_run(tmp_path):
    cfg = resolve_train("stage1", "paper", data=("droid/",), out=str(tmp_path), encoder_source=str(tmp_path))
    assert (cfg.optim.batch_size, cfg.run.steps) == (256, 300_000)
    # bf16 autocast where the device computes it natively (tests/test_precision.py resolves it)
    assert (cfg.optim.mixed_precision, cfg.optim.preferred_precision) == ("auto", "bf16")
    assert (cfg.optim.lr, cfg.optim.lr_end_factor, cfg.optim.ema_power) == (1e-4, 0.1, 0.75)
    assert (
        cfg.data.cameras == ("exterior_1_left", "exterior_2_left", "wrist_left") and not cfg.policy.use_state
    )
    assert cfg.distill.maps == ("mid",) + tuple(f"us{i}" for i in range(1, 11))
    assert (cfg.distill.lambda_0, cfg.distill.lambda_min, cfg.distill.decay_fraction) == (0.1, 0.001, 0.5)
    assert cfg.policy.fpn.width == 256 and cfg.policy.readout.heads == 8 and cfg.policy.image_size == 256
    assert cfg.policy.head.down_dims == (256, 512, 1024)


def test_config_file_roundtrip_and_cli_overrides(demo_file, tmp_path):
    from robot_dift.cli import main

    cfg = _cfg(demo_file, tmp_path / "a")
    from robot_dift.config import save_config

    save_config(cfg, tmp_path / "cfg.json")
    assert load_config(TrainConfig, tmp_path / "cfg.json") == cfg
    assert (
        main(["train", "stage1", "--config", str(tmp_path / "cfg.json"), "--lr", "3e-4", "--print-config"])
        == 0
    )


def test_robot_dino_stage1_trains_the_student_heads_readout_and_policy_only(demo_file, tmp_path):
    cfg = _cfg(
        demo_file,
        tmp_path / "rd",
        encoder="robot-dino",
        overrides={"run.steps": 2, "distill.maps": ("L2", "L11")},
    )
    assert cfg.distill.maps == ("L2", "L11") and cfg.policy.fpn.maps == ("L2", "L5", "L8", "L11")
    from robot_dift.data import open_dataset
    from robot_dift.train.stages import TrainJob

    job = TrainJob(cfg, progress=False)
    module = job.accelerator.unwrap_model(job.module)
    teacher = module.distiller.teacher
    assert not any(p.requires_grad for p in teacher.parameters())
    before = {k: v.clone() for k, v in teacher.state_dict().items()}
    summary = job.run()
    assert all(torch.equal(before[k], v) for k, v in teacher.state_dict().items())  # the Teacher never moved
    rows = [json.loads(x) for x in (tmp_path / "rd" / "metrics.jsonl").read_text().splitlines()]
    assert rows[0]["align/L2"] == pytest.approx(0.0, abs=1e-6)  # Student == Teacher at step 0: no drift yet
    assert summary["feature_cache"] == "none"
    exported = load_config.__module__  # noqa: F841
    stage2 = _cfg(
        demo_file,
        tmp_path / "rd2",
        "stage2",
        {"run.steps": 1},
        encoder_source=str(tmp_path / "rd" / "backbone_ema"),
    )
    assert stage2.policy.encoder.name == "robot-dino" and stage2.policy.freeze_encoder
    assert train(stage2, progress=False)["feature_cache"] == "maps"
    del open_dataset


def test_no_alignment_runs_no_teacher(demo_file, tmp_path):
    cfg = _cfg(demo_file, tmp_path / "na", overrides={"run.steps": 1, "distill.lambda_mode": "no-align"})
    from robot_dift.train.stages import TrainJob

    job = TrainJob(cfg, progress=False)
    assert job.accelerator.unwrap_model(job.module).distiller is None
    job.run()
    row = json.loads((tmp_path / "na" / "metrics.jsonl").read_text().splitlines()[0])
    assert "loss/align" not in row and "lambda" not in row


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
        "resnet18-gn",
        "--encoder-opt",
        "width=16",
        "--readout",
        "native",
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
    from robot_dift.train import stages

    real_forward = stages.TrainModule.forward

    def forward(self, batch, step, sample_ids):
        loss, logs = real_forward(self, batch, step, sample_ids)
        return (loss * float("nan") if step == 1 else loss), logs

    monkeypatch.setattr(stages.TrainModule, "forward", forward)
    cfg = _cfg(
        demo_file,
        tmp_path / "nan",
        "stage2",
        {"run.steps": 3, "run.save_every": 1, "run.keep_checkpoints": 3},
        encoder="resnet18-gn",
        encoder_fields={"width": 16},
        readout_kind="native",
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


def test_stochastic_frozen_encoder_caches_noise_draws_and_reads_one_per_image(demo_file, tmp_path):
    from robot_dift.constants import OBS_FEATURES
    from robot_dift.train.stages import select_noise_draws

    cfg = _cfg(
        demo_file, tmp_path / "dift", "stage2", {"run.steps": 2, "data.noise_draws": 3}, encoder="dift"
    )
    summary = train(cfg, progress=False)
    assert summary["feature_cache"] == "maps"
    from safetensors import safe_open

    files = sorted((tmp_path / "dift" / "cache").rglob("episode_*.safetensors"))
    with safe_open(str(files[0]), "pt") as f:
        assert f.get_tensor("us8").shape[1] == 3  # (T, K=3, C, H, W)
    maps = {
        "us8": torch.arange(2 * 2 * 2 * 3, dtype=torch.float32)
        .reshape(2, 2, 2, 3, 1, 1, 1)
        .expand(-1, -1, -1, -1, 4, 2, 2)
    }
    picked = select_noise_draws({OBS_FEATURES: maps}, KeyedRandom(0, 5, [0, 1]))[OBS_FEATURES]["us8"]
    assert picked.shape == (2, 2, 2, 4, 2, 2)
    again = select_noise_draws({OBS_FEATURES: maps}, KeyedRandom(0, 5, [0, 1]))[OBS_FEATURES]["us8"]
    assert torch.equal(picked, again)  # keyed: the same step reads the same draws
    draw = picked[..., 0, 0, 0] - maps["us8"][:, :, :, 0, 0, 0, 0]  # which draw each image read
    assert set(draw.flatten().tolist()) <= {0.0, 1.0, 2.0}


def test_stage2_with_another_readout_starts_it_fresh(demo_file, stage1_export, tmp_path):
    cfg = _cfg(
        demo_file,
        tmp_path / "c",
        "stage2",
        {"run.steps": 1},
        encoder_source=str(stage1_export),
        readout_kind="concat",
    )
    assert not cfg.policy.init_fpn_from_export and cfg.policy.fpn.mode == "s2fpn"  # the policy builds concat
    policy = load_policy(train(cfg, progress=False)["policy"])
    assert policy.config.fpn.mode == "concat" and policy.config.readout_kind == "concat"


def test_train_speed_bench_times_the_training_step(demo_file, stage1_export, tmp_path):
    from robot_dift.cli import main

    out = tmp_path / "bench" / "train_speed.json"
    argv = ["bench", "train", "--data", demo_file, "--backbone", str(stage1_export), "--size", "32"]
    assert (
        main(
            [
                *argv,
                "--steps",
                "2",
                "--warmup",
                "1",
                "--noise-samples",
                "2",
                "--resnet-width",
                "16",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    result = json.loads(out.read_text())
    rows = result["rows"]
    assert list(rows) == ["stage1/inputs", "stage1/none", "stage2/maps", "stage2/none", "reference"]
    assert [rows[k]["feature_cache"] for k in rows] == ["inputs", "none", "maps", "none", "none"]
    assert all(
        r["samples_per_s"] > 0 and r["noise_samples_per_obs"] == 2 and r["steps_timed"] == 2
        for r in rows.values()
    )
    assert rows["stage2/maps"]["trainable_params"] == rows["stage2/none"]["trainable_params"]
    assert result["ratios"]["stage1_cache_vs_no_cache"] > 0 and result["command"].startswith(
        "robot-dift bench train"
    )
    assert "stage1/inputs" in out.with_suffix(".md").read_text()
