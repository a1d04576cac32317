"""The simulator benchmark measures real work and writes JSON + a table."""

import json

import pytest

from robot_dift.bench import sim_speed


def test_env_step_timing_is_measured():
    r = sim_speed.measure_env_steps(size=32, workers=1, steps=10)
    assert r["steps_per_s"] > 0 and r["ms_per_step"] == pytest.approx(1e3 / r["steps_per_s"])


@pytest.mark.slow
def test_benchmark_script_writes_json_and_table(tmp_path, capsys):
    out = tmp_path / "sim.json"
    argv = [
        "--out",
        str(out),
        "--steps",
        "10",
        "--sizes",
        "32",
        "--workers",
        "1,2",
        "--demo-tasks",
        "handle-press-v3",
        "--demo-episodes",
        "1",
        "--demo-size",
        "32",
        "--eval-episodes",
        "1",
    ]
    assert sim_speed.main(argv) == 0
    result = json.loads(out.read_text())
    assert [r["workers"] for r in result["env_steps"]] == [1, 2]
    assert all(r["episodes_per_minute"] > 0 for r in result["demos"] + result["eval"])
    assert result["eval"][0]["success_rate"] == 1.0  # the scripted expert through the loop
    assert "scaling @ 32 px" in capsys.readouterr().out
