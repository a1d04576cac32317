import dataclasses
import json
import subprocess
import sys
from unittest import mock

import numpy as np
import pytest
import torch

from robot_dift.quickstart import (
    QuickstartConfig,
    WeakTeacherError,
    _paths,
    _success_rows,
    _train_cmd,
    format_plan,
    format_summary,
    plan,
    plan_total_s,
    resolved_precisions,
    results_without_timings,
    run_quickstart,
    step_teacher_check,
    train_config,
)
from robot_dift.teacher.baseline import (
    TeacherCheck,
    check_teacher_report,
    mean_frame_mse,
    zero_prediction_loss,
)


def test_plan_is_what_dry_run_prints_and_marks_done_steps(capsys, tmp_path):
    cfg = QuickstartConfig(
        out=str(tmp_path / "qs"), teacher_vae_steps=123, teacher_unet_steps=45, stage1_steps=67
    )
    steps = plan(cfg)
    assert [s.name for s in steps] == [
        "demos", "teacher", "stage1", "stage2", "reference", "eval_reference", "eval_robot_dift", "report",
    ]  # fmt: skip
    assert not any(s.done for s in steps)
    # the estimate is the critical path of the step counts: 100 more Stage II steps (lane A) add their cost
    from robot_dift.quickstart import _EST

    longer = plan_total_s(plan(dataclasses.replace(cfg, stage2_steps=cfg.stage2_steps + 100)))
    assert longer - plan_total_s(steps) == pytest.approx(100 * _EST["stage2_step_s"])
    assert run_quickstart(cfg, dry_run=True) is None
    out = capsys.readouterr().out
    assert out.strip() == format_plan(cfg)
    for s in steps:  # every step with its step counts, none marked done
        assert f"[    ] {s.name:<16}{s.what}" in out
    assert "VAE 123 steps" in out and "U-Net 45 steps" in out and "67 steps x batch 16" in out
    assert "step counts" in out and "remaining" not in out
    assert not (tmp_path / "qs").exists()  # nothing run

    paths = _paths(cfg)  # what a finished demos + teacher + Stage I leave behind
    paths["pretrain_demos"].parent.mkdir(parents=True)
    paths["pretrain_demos"].touch()
    paths["target_demos"].touch()
    (paths["teacher"]).mkdir()
    (paths["teacher"] / "robot_dift_source.json").write_text("{}")
    (paths["stage1"] / "backbone_ema").mkdir(parents=True)
    run_quickstart(cfg, dry_run=True)
    out = capsys.readouterr().out
    marks = {s.name: s.done for s in plan(cfg)}
    assert marks == {**dict.fromkeys(marks, False), "demos": True, "teacher": True, "stage1": True}
    for name, done in marks.items():
        assert (f"[done] {name:<16}" in out) == done
    assert "remaining" in out
    assert plan_total_s(plan(cfg), remaining=True) < plan_total_s(plan(cfg))


def test_steps_not_budgets_by_default(tmp_path):
    from helpers import tiny_policy

    cfg = QuickstartConfig(out=str(tmp_path / "qs"))
    paths = _paths(cfg)
    tiny_policy().save_encoder_export(paths["stage1"] / "backbone_ema")
    for lane in ("stage2", "reference"):
        run = train_config(cfg, paths, lane).run
        assert run.time_budget_s is None and run.steps == cfg.stage2_steps
    budgeted = QuickstartConfig(out=str(tmp_path / "qs"), budget=True)
    assert train_config(budgeted, paths, "stage2").run.time_budget_s == budgeted.stage2_budget_s
    assert "wall-clock budgets" in format_plan(budgeted)


def test_config_errors(tmp_path):
    with pytest.raises(ValueError, match="disjoint"):
        QuickstartConfig(pretrain_tasks=("button-press-topdown-v3",))
    with pytest.raises(ValueError, match="sd-source"):
        QuickstartConfig(preset="paper")
    with pytest.raises(ValueError, match="did you mean|Did you mean"):
        QuickstartConfig(target_tasks=("peg-insert-sid-v3",))
    with pytest.raises(ValueError, match="noise_samples=0"):
        QuickstartConfig(noise_samples=0)
    with pytest.raises(ValueError, match="policy_lr=0"):
        QuickstartConfig(policy_lr=0.0)
    with pytest.raises(ValueError, match="teacher_unet_steps=0"):
        QuickstartConfig(teacher_unet_steps=0)
    res = subprocess.run(
        [sys.executable, "-m", "robot_dift.cli", "quickstart", "--target-tasks", "nope-v3", "--dry-run"],
        capture_output=True,
        text=True,
    )
    assert res.returncode == 2 and "nope-v3" in res.stderr and "Traceback" not in res.stderr
    # a run folder holding other settings is refused, naming what differs
    out = tmp_path / "qs"
    out.mkdir()
    (out / "quickstart_config.json").write_text(
        json.dumps({**QuickstartConfig(out=str(out)).content(), "stage1_steps": 5})
    )
    from robot_dift.quickstart import _check_resume

    with pytest.raises(ValueError, match=f"stage1_steps: 5 -> {QuickstartConfig().stage1_steps}"):
        _check_resume(QuickstartConfig(out=str(out)))
    _check_resume(QuickstartConfig(out=str(out), stage1_steps=5, workers=1))  # workers do not matter


@pytest.mark.parametrize("use_state", [False, True])
def test_reference_and_stage2_get_identical_training_settings(tmp_path, use_state):
    """The fairness contract of the table: same data, inputs, steps and policy training for both rows."""
    from helpers import tiny_policy

    cfg = QuickstartConfig(out=str(tmp_path / "qs"), use_state=use_state, policy_lr=3e-4, noise_samples=2)
    paths = _paths(cfg)
    tiny_policy().save_encoder_export(paths["stage1"] / "backbone_ema")  # what Stage I leaves behind
    ours, ref = train_config(cfg, paths, "stage2"), train_config(cfg, paths, "reference")
    assert ours.stage == ref.stage == "stage2"
    assert ours.optim == ref.optim and ours.data == ref.data
    assert ours.run == ref.run.replace(out=ours.run.out) and ours.run.out != ref.run.out
    encoder_side = {"encoder", "readout_kind", "fpn", "freeze_encoder", "init_fpn_from_export"}
    mine, theirs = ours.policy.to_dict(), ref.policy.to_dict()
    assert {k for k in mine if mine[k] != theirs[k]} <= encoder_side
    assert ours.policy.head == ref.policy.head and ours.policy.readout == ref.policy.readout
    assert ours.optim.lr == 3e-4 and ours.policy.head.noise_samples_per_obs == 2
    assert ours.policy.use_state == use_state and ours.data.cameras == cfg.cameras
    assert ours.policy.encoder.name == "robot-dift" and ours.policy.freeze_encoder
    assert ref.policy.encoder.name == "resnet18-gn" and ref.policy.encoder.width == cfg.reference_width
    assert not ref.policy.freeze_encoder  # Diffusion Policy's encoder trains from scratch
    # the lanes are handed these configs, not argv strings
    cmd = _train_cmd(ours, paths["stage2"])
    from robot_dift.config import load_config
    from robot_dift.train.config import TrainConfig

    assert load_config(TrainConfig, cmd[cmd.index("--config") + 1]) == ours


def test_precisions_resolve_to_fp32_on_a_cpu_without_native_bf16(tmp_path):
    cfg = QuickstartConfig(out=str(tmp_path / "qs"))
    with (
        mock.patch("torch.cpu._is_avx512_bf16_supported", return_value=False),
        mock.patch("torch.cpu._is_amx_tile_supported", return_value=False),
        mock.patch("torch.cuda.is_available", return_value=False),
    ):
        resolved = resolved_precisions(cfg)
    assert set(resolved) == {"teacher_vae", "teacher_unet", "train"}
    assert {k: v["resolved"] for k, v in resolved.items()} == dict.fromkeys(resolved, "fp32")
    assert not any(v["emulated"] for v in resolved.values())
    with (  # the same question on a CPU with AMX: the VAE (which prefers bf16) gets it - the mock is live
        mock.patch("torch.cpu._is_avx512_bf16_supported", return_value=False),
        mock.patch("torch.cpu._is_amx_tile_supported", return_value=True),
        mock.patch("torch.cuda.is_available", return_value=False),
    ):
        assert resolved_precisions(cfg)["teacher_vae"]["resolved"] == "bf16"


def test_baselines_by_hand():
    train = torch.zeros(4, 3, 2, 2, dtype=torch.uint8)
    train[:2] = 255  # mean frame: 127.5 -> 0.0 on [-1, 1]
    held = torch.full((2, 3, 2, 2), 255, dtype=torch.uint8)  # 1.0 on [-1, 1]
    assert mean_frame_mse(train, held) == pytest.approx(1.0)
    assert mean_frame_mse(held, held) == pytest.approx(0.0)
    with pytest.raises(ValueError, match="one size"):
        mean_frame_mse(train, torch.zeros(2, 3, 4, 4, dtype=torch.uint8))
    noise = torch.tensor([[1.0, -2.0], [0.0, 1.0]])
    assert zero_prediction_loss(noise) == pytest.approx(1.5)
    assert zero_prediction_loss([noise, torch.zeros(4)]) == pytest.approx(0.75)
    report = {
        "held_out": {
            "recon_mse": 0.019,
            "mean_frame_mse": 0.080,
            "denoise_loss": {"teacher": [0.1, 0.3], "zero_prediction": 1.0},
        },
        "vae": {"steps": 227},
        "unet": {"steps": 69},
    }
    ok = check_teacher_report(report)
    assert ok.passed and ok.message() == "" and ok.denoise_loss == pytest.approx(0.2)
    assert ok.steps == {"vae": 227, "unet": 69}
    weak = check_teacher_report({**report, "held_out": {**report["held_out"], "recon_mse": 0.160}})
    assert weak.vae_ok is False and weak.unet_ok and not weak.passed
    assert "reconstruction MSE 0.160 is not below the mean frame's 0.080" in weak.message()
    assert "denoising" not in weak.message()
    both = TeacherCheck(0.16, 0.08, 1.07, 1.0, {"vae": 2, "unet": 1})
    msg = both.message("the teacher", "do X")
    assert "\n" not in msg and msg.endswith("; do X") and "VAE 2 steps, U-Net 1 steps" in msg
    assert "denoising loss 1.070 is not below predicting zero's 1.000" in msg
    with pytest.raises(ValueError, match="not a tiny-teacher report"):
        check_teacher_report({"vae": {}})


@pytest.fixture(scope="module")
def one_step_teacher(tmp_path_factory):
    """A tiny teacher trained for 1 VAE step and 1 U-Net step, in a quickstart run folder."""
    from test_teacher_pretrain import TINY, _scene

    from robot_dift.data import Episode, write_robomimic_hdf5
    from robot_dift.teacher import pretrain_teacher

    root = tmp_path_factory.mktemp("qs_weak")
    data = root / "demos.hdf5"
    eps = [
        Episode(
            actions=np.zeros((6, 4), np.float32),
            images={"corner": _scene(6, i), "gripperPOV": _scene(6, 10 + i)},
            instruction=["press the button down from above", "pull the drawer open by its handle"][i % 2],
        )
        for i in range(4)
    ]
    write_robomimic_hdf5(data, eps, env_args={"env_name": "multi", "type": "metaworld", "env_kwargs": {}})
    cfg = QuickstartConfig(out=str(root / "qs"))
    pretrain_teacher(
        [data], _paths(cfg)["teacher"], progress=False, **{**TINY, "vae_steps": 1, "unet_steps": 1}
    )
    return cfg


def test_a_one_step_teacher_is_refused_with_one_line(one_step_teacher, capsys):
    from helpers import run_cli

    cfg = one_step_teacher
    paths = _paths(cfg)
    with pytest.raises(WeakTeacherError) as err:
        step_teacher_check(cfg, paths)
    msg = str(err.value)
    assert "\n" not in msg and "does not beat the trivial baselines (VAE 1 steps, U-Net 1 steps)" in msg
    assert "--allow-weak-teacher" in msg and "samples.png" in msg and "--teacher-vae-steps" in msg
    # through the command line: exit 2 and that one line, no traceback
    with mock.patch(
        "robot_dift.quickstart.run_quickstart", side_effect=lambda c, dry_run: step_teacher_check(c, paths)
    ):
        code, stderr = run_cli(["quickstart", "--out", cfg.out])
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert code == 2 and len(lines) == 1 and "does not beat the trivial baselines" in lines[0], stderr
    assert "Traceback" not in stderr
    # --allow-weak-teacher continues, with the warning in the record that goes into results.json
    allowed = QuickstartConfig(out=cfg.out, allow_weak_teacher=True)
    record = step_teacher_check(allowed, paths)
    assert record["checked"] and not record["passed"] and "does not beat" in record["warning"]


def test_summary_gives_k_of_n_wilson_intervals_and_paths(tmp_path):
    cfg = QuickstartConfig(out=str(tmp_path / "qs"))
    results = {
        "Robot-DIFT": {
            "tasks": {"button-press-topdown-v3": {"successes": 27, "episodes": 50, "success_rate": 0.54}},
            "average": 0.54,
        },
        "DP": {
            "tasks": {"button-press-topdown-v3": {"successes": 0, "episodes": 50, "success_rate": 0.0}},
            "average": 0.0,
        },
    }
    rows = _success_rows(results)
    assert rows[0]["ci95"] == [pytest.approx(0.4040, abs=1e-4), pytest.approx(0.6703, abs=1e-4)]
    assert rows[1]["ci95"][0] == 0.0
    report = {
        "rows": rows,
        "averages": {k: v["average"] for k, v in results.items()},
        "mode": "steps",
        "steps": {"teacher_vae": 280, "teacher_unet": 130, "stage1": 130, "stage2": 2000, "reference": 2000},
        "teacher_check": None,
        "wall_time_s": {"demos": 60.0, "teacher": 400.0, "teacher_cpu": 390.0, "teacher_detail": {}},
        "warnings": ["the tiny teacher is weak"],
        "files": {
            "results_json": f"{cfg.out}/results.json",
            "teacher_samples_png": f"{cfg.out}/teacher/samples.png",
        },
    }
    text = format_summary(report, cfg)
    assert "27/50" in text and "[0.40, 0.67]" in text and "0/50" in text and "[0.00, 0.07]" in text
    assert f"{cfg.out}/results.json" in text and f"{cfg.out}/teacher/samples.png" in text
    assert "teacher VAE 280, U-Net 130; Stage I 130, Stage II 2000, reference 2000" in text
    assert "WARNING: the tiny teacher is weak" in text and "teacher_cpu" not in text


def test_training_bar_counts_steps_even_with_a_budget():
    from robot_dift.train.runner import _Progress

    bar = _Progress("vae", 0, 280, 420.0, True)
    bar.update(3, 12.0, {"loss": "0.1"})
    assert (bar.bar.total, bar.bar.n, bar.bar.unit) == (280, 3, "step")
    assert bar.bar.postfix and "budget=12/420s" in bar.bar.postfix
    bar.close()


@pytest.mark.slow
def test_tiny_quickstart_twice_gives_identical_results(tmp_path):
    """The whole pipeline at the smallest settings (minutes), twice in two folders: results.json apart
    from its wall times, and every weights file, are bitwise identical; a third call resumes."""
    settings = dict(
        pretrain_tasks=("drawer-open-v3",),
        target_tasks=("button-press-topdown-v3",),
        pretrain_episodes=2,
        target_episodes=2,
        eval_episodes=2,
        teacher_vae_steps=3,
        teacher_unet_steps=2,
        teacher_random_frames=0,
        stage1_steps=2,
        stage2_steps=3,
        eval_max_steps=30,
        allow_weak_teacher=True,  # 3 steps do not beat the baselines: warned, not stopped
    )
    a = run_quickstart(QuickstartConfig(out=str(tmp_path / "a"), **settings))
    b = run_quickstart(QuickstartConfig(out=str(tmp_path / "b"), **settings))
    assert a["steps"] == {
        "teacher_vae": 3, "teacher_unet": 2, "stage1": 2, "stage2": 3, "reference": 3, "eval_episodes_per_task": 2,
    }  # fmt: skip
    assert a["warnings"] and "does not beat" in a["warnings"][0]
    assert len(a["weights_sha256"]) >= 4 and a["weights_sha256"] == b["weights_sha256"]
    on_disk = json.loads((tmp_path / "a" / "results.json").read_text())
    assert results_without_timings(on_disk) == results_without_timings(
        json.loads((tmp_path / "b" / "results.json").read_text())
    )
    assert {r["policy"] for r in a["rows"]} == {"Robot-DIFT", "DP ResNet-18-GN/2 (width 32)"}
    again = run_quickstart(QuickstartConfig(out=str(tmp_path / "a"), **settings))  # resumes: all done
    assert again["rows"] == a["rows"]


def test_job_wall_time_is_the_process_own_not_the_wait(tmp_path):
    import time

    from robot_dift.quickstart import _Job

    wall: dict[str, float] = {}
    job = _Job(
        "reference",
        [sys.executable, "-c", "import time; time.sleep(0.2)"],
        {"reference": tmp_path / "r"},
        wall,
    )
    time.sleep(3.0)  # the quickstart waits for the reference only after Stage I
    job.wait()
    assert 0.2 <= wall["reference"] < 2.5
    assert 0.0 < wall["reference_cpu"] < wall["reference"]  # its own CPU seconds (it mostly slept)
    failing = _Job("stage2", [sys.executable, "-c", "raise SystemExit(3)"], {"stage2": tmp_path / "s"}, wall)
    with pytest.raises(RuntimeError, match="stage2 failed \\(exit 3\\)"):
        failing.wait()
