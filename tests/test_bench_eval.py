import json

from helpers import tiny_policy

from robot_dift.cli import main


def test_bench_eval_rows_ratios_and_identical_records(tmp_path, capsys):
    tiny_policy().save_pretrained(tmp_path / "policy")
    out = tmp_path / "eval_speed.json"
    argv = ["bench", "eval", "--policy", str(tmp_path / "policy"), "--tasks", "handle-press-v3"]
    argv += ["--episodes", "2", "--workers", "1", "--batches", "2", "--max-steps", "16", "--out", str(out)]
    assert main(argv) == 0
    result = json.loads(out.read_text())
    for name in ("policy", "scripted-expert"):
        rows = result["results"][name]
        assert list(rows) == ["baseline", "batch=1", "batch=2"]
        assert rows["baseline"]["speedup_vs_baseline"] == 1.0
        assert all(r["episodes"] == 2 and r["episodes_per_minute"] > 0 for r in rows.values())
        assert all(r["episodes_differing_from_baseline"] == 0 for r in rows.values())
    assert rows["batch=2"]["policy_calls"] == rows["baseline"]["policy_calls"]
    assert "| scripted-expert | batch=2 |" in out.with_suffix(".md").read_text()


def test_bench_eval_adds_rows_per_precision_and_rejects_unknown_ones(tmp_path, capsys):
    from robot_dift.constants import PRECISIONS
    from robot_dift.policy.inference import DTYPES

    # the light list the CLIs check is the torch mapping plus "auto" (resolved by robot_dift.precision)
    assert ("auto", *DTYPES) == PRECISIONS
    tiny_policy().save_pretrained(tmp_path / "policy")
    out = tmp_path / "eval_speed.json"
    argv = ["bench", "eval", "--policy", str(tmp_path / "policy"), "--tasks", "handle-press-v3"]
    argv += ["--no-expert", "--episodes", "1", "--workers", "1", "--batches", "2", "--max-steps", "8"]
    argv += ["--out", str(out)]
    assert main([*argv, "--dtypes", "fp32,bf16"]) == 0
    rows = json.loads(out.read_text())["results"]["policy"]
    assert list(rows) == ["baseline", "batch=1", "batch=2", "batch=1 bf16", "batch=2 bf16"]
    assert rows["batch=2 bf16"]["dtype"] == "bf16" and rows["baseline"]["dtype"] == "fp32"
    assert main([*argv, "--dtypes", "fp8"]) == 2
    assert "--dtypes 'fp8'" in capsys.readouterr().err
