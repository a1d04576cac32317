"""`robot-dift bench report` on hand-made inputs: eval + grid success, latency rows, episodes/min."""

import json

import pytest

from robot_dift.bench import report as R


@pytest.fixture
def sources(tmp_path):
    (tmp_path / "eval").mkdir()
    (tmp_path / "eval" / "results.json").write_text(
        json.dumps(
            {"name": "Robot-DIFT", "average": 0.75, "contact_sensitive_average": 0.5, "episodes_found": 40}
        )
    )
    grid = {
        "cells": [
            {"arm": "dinov2", "task": "a", "seed": 0, "successes": 3, "episodes": 10},
            {"arm": "dinov2", "task": "b", "seed": 0, "successes": 5, "episodes": 10},
            {"arm": "clip", "task": "a", "seed": 0, "successes": 1, "episodes": 10},
        ],
        "arms": {
            "dinov2": {"average": 0.4, "contact_sensitive_average": 0.3},
            "clip": {"average": None, "contact_sensitive_average": None},
        },
    }
    (tmp_path / "grid").mkdir()
    (tmp_path / "grid" / "results.json").write_text(json.dumps(grid))
    rec = lambda m, v, d, ms, mem: {
        "model": m, "views": v, "dtype": d, "median_ms": ms, "cpu_median_ms": ms / 2, "peak_mem_mb": mem,
        "loadavg_1min": [1.0, 2.0],
    }  # fmt: skip
    latency = {
        "records": [
            rec("policy_chunk", 1, "fp32", 900.0, 10.0),
            rec("policy_chunk", 2, "fp32", 2000.0, 20.0),
            rec("policy_chunk", 2, "bf16", 1500.0, 15.0),
            rec("dinov2_b14", 2, "bf16", 100.0, 5.0),
        ]
    }
    (tmp_path / "lat.json").write_text(json.dumps(latency))
    speed = {
        "results": {
            "policy": {"baseline": {"episodes_per_minute": 2.0}, "batch=8": {"episodes_per_minute": 9.5}}
        }
    }
    (tmp_path / "speed.json").write_text(json.dumps(speed))
    return tmp_path


def test_report_joins_every_source_by_policy(sources, tmp_path):
    out = R.write_report(
        tmp_path / "out",
        success=[f"robot-dift={sources / 'eval'}", str(sources / "grid")],
        latency=[
            f"robot-dift={sources / 'lat.json'}:policy_chunk",
            f"dinov2={sources / 'lat.json'}:dinov2_b14",
        ],
        speed=[f"robot-dift={sources / 'speed.json'}", f"dinov2={sources / 'speed.json'}:policy:baseline"],
    )
    p = out["policies"]
    assert list(p) == ["robot-dift", "dinov2", "clip"]
    rd = p["robot-dift"]
    assert (rd["success"], rd["contact_success"], rd["episodes"]) == (0.75, 0.5, 40)
    # the most views measured, the fastest precision: 2 views, bf16
    assert (rd["chunk_ms"], rd["chunk_cpu_ms"], rd["peak_mem_mb"]) == (1500.0, 750.0, 15.0)
    assert rd["latency_row"] == "policy_chunk (2 views, bf16)"
    assert (rd["episodes_per_min"], rd["speed_row"]) == (9.5, "batch=8")  # the fastest row by default
    assert (
        p["dinov2"]["success"] == 0.4
        and p["dinov2"]["episodes"] == 20
        and p["dinov2"]["episodes_per_min"] == 2.0
    )
    assert p["clip"]["success"] is None and "chunk_ms" not in p["clip"]  # missing: left empty
    md = (tmp_path / "out" / "report.md").read_text()
    assert "| robot-dift | 0.75 | 0.50 | 40 | 1500.0 | 750.0 | 15 | 9.5 |" in md
    assert "| clip | - | - | 10 | - | - | - | - |" in md
    assert json.loads((tmp_path / "out" / "report.json").read_text())["policies"] == p
    assert (tmp_path / "out" / "report.png").stat().st_size > 1000
    fp32 = R.read_latency(f"{sources / 'lat.json'}:policy_chunk@fp32")
    assert fp32["chunk_ms"] == 2000.0


def test_report_errors_and_cli(sources, tmp_path, capsys):
    with pytest.raises(ValueError, match="name the policy"):
        R.collect([], [f"{sources / 'lat.json'}:policy_chunk"], [])
    with pytest.raises(KeyError, match="no row 'policy_chunk_onnx'"):
        R.read_latency(f"{sources / 'lat.json'}:policy_chunk_onnx")
    with pytest.raises(FileNotFoundError, match="no results.json"):
        R.read_success(tmp_path / "nothing")
    with pytest.raises(ValueError, match="nothing to report"):
        R.collect([], [], [])
    from robot_dift import cli

    argv = ["bench", "report", "--out", str(tmp_path / "o"), "--success", f"rd={sources / 'eval'}"]
    assert cli.main(argv) == 0
    assert "| rd | 0.75 |" in capsys.readouterr().out
