import json
import subprocess
import sys

import pytest

from robot_dift.quickstart import QuickstartConfig, _paths, _reference_cmd, _stage2_cmd, plan, run_quickstart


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


def _flags(cmd: list[str]) -> dict[str, str | bool]:
    out, i = {}, 0
    while i < len(cmd):
        if cmd[i].startswith("--"):
            has_value = i + 1 < len(cmd) and not cmd[i + 1].startswith("--")
            out[cmd[i]] = cmd[i + 1] if has_value else True
            i += 2 if has_value else 1
        else:
            i += 1
    return out


@pytest.mark.parametrize("use_state", [False, True])
def test_reference_and_stage2_get_identical_training_settings(tmp_path, use_state):
    """The fairness contract of the table: same data, inputs, budget and policy training for both rows."""
    cfg = QuickstartConfig(out=str(tmp_path / "qs"), use_state=use_state, policy_lr=3e-4, noise_samples=2)
    paths = _paths(cfg)
    ours, ref = _flags(_stage2_cmd(cfg, paths)), _flags(_reference_cmd(cfg, paths))
    only_ours, only_ref = {"--backbone"}, {"--encoder", "--resnet-width"}
    assert set(ours) - only_ours == set(ref) - only_ref
    for flag in set(ours) - only_ours - {"--out"}:
        assert ours[flag] == ref[flag], flag
    assert ours["--lr"] == "0.0003" and ours["--noise-samples"] == "2"
    assert ("--state" in ours) == use_state
    assert ours["--out"] != ref["--out"]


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
