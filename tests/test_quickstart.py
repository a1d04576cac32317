import json
import subprocess
import sys

import pytest

from robot_dift.quickstart import QuickstartConfig, _paths, _train_cmd, plan, run_quickstart, train_config


def test_plan_and_dry_run(capsys, tmp_path):
    cfg = QuickstartConfig(out=str(tmp_path / "qs"))
    steps = plan(cfg)
    assert [s[0] for s in steps] == ["demos", "teacher", "stage1", "stage2", "eval"]
    assert sum(s[2] for s in steps) < 30 * 60  # the default plan fits the 30-minute CPU budget
    assert run_quickstart(cfg, dry_run=True) is None
    out = capsys.readouterr().out
    assert "total" in out and "button-press-topdown-v3" not in out  # plan lines, nothing run
    assert not (tmp_path / "qs").exists()


def test_config_errors():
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
    res = subprocess.run(
        [sys.executable, "-m", "robot_dift.cli", "quickstart", "--target-tasks", "nope-v3", "--dry-run"],
        capture_output=True,
        text=True,
    )
    assert res.returncode == 2 and "nope-v3" in res.stderr and "Traceback" not in res.stderr


@pytest.mark.parametrize("use_state", [False, True])
def test_reference_and_stage2_get_identical_training_settings(tmp_path, use_state):
    """The fairness contract of the table: same data, inputs, budget and policy training for both rows."""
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


@pytest.mark.slow
def test_quickstart_end_to_end_small(tmp_path):
    """The whole pipeline at the smallest settings (minutes): every step runs and the report has its keys."""
    cfg = QuickstartConfig(
        out=str(tmp_path / "qs"),
        pretrain_tasks=("drawer-open-v3",),
        pretrain_episodes=2,
        target_episodes=2,
        eval_episodes=1,
        teacher_budget_s=20,
        teacher_random_frames=40,
        stage1_budget_s=10,
        stage2_budget_s=10,
        eval_max_steps=40,
    )
    report = run_quickstart(cfg)
    assert {"rows", "wall_time_s"} <= set(report)
    assert {r["policy"] for r in report["rows"]} == {"Robot-DIFT", "DP ResNet-18-GN/2 (width 32)"}
    assert all(0.0 <= r["success"] <= 1.0 and r["episodes"] == 1 for r in report["rows"])
    assert json.loads((tmp_path / "qs" / "results.json").read_text())["rows"] == report["rows"]
    assert (tmp_path / "qs" / "training_curves.png").stat().st_size > 0
    again = run_quickstart(cfg)  # resumes: every step is found done
    assert again["rows"] == report["rows"]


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
    time.sleep(1.5)  # the quickstart waits for the reference only after Stage I
    job.wait()
    assert 0.2 <= wall["reference"] < 1.2
    failing = _Job("stage2", [sys.executable, "-c", "raise SystemExit(3)"], {"stage2": tmp_path / "s"}, wall)
    with pytest.raises(RuntimeError, match="stage2 failed \\(exit 3\\)"):
        failing.wait()
