"""The comparison grid's backbones as diagnostic sources, end to end through the command line, and the
correlation of the diagnostics with a grid's closed-loop success (hand-made cases)."""

import json

import pytest
import torch
from helpers import tiny_policy

from robot_dift.cli import main
from robot_dift.diagnose.correlate import arm_success, correlate_grid, parse_mapping, read_grid

CLI_TINY = ["--tasks", "button-press-v3", "--size", "48", "--episodes", "0,1", "--points", "8",
            "--probe-samples", "8", "--perturb-mm", "5", "--perturb-deg", "2", "--demo-steps", "6",
            "--pairs", "moved,camera", "--grid", "4", "--sensitivity-points", "3"]  # fmt: skip


@pytest.fixture(scope="module")
def grid_sources(tmp_path_factory, tiny_folder):
    """Tiny stand-ins of every backbone of the comparison grid, as `LABEL=SPEC` strings."""
    root = tmp_path_factory.mktemp("grid_backbones")
    torch.manual_seed(0)
    tiny_policy().save_encoder_export(root / "rd" / "backbone_ema")  # Robot-DIFT Stage I export
    tiny_policy("dinov2").encoder.save_pretrained(root / "dino")  # the DINO stand-in export
    tiny_policy("robot-dino").save_encoder_export(root / "rdino" / "backbone_ema")  # Robot-DINO Stage I
    tiny_policy("resnet18-gn", "native").save_pretrained(root / "resnet_policy")  # a trained ResNet policy
    return {
        "robot-dift": f"backbone:{root / 'rd' / 'backbone_ema'}",
        "dift": f"encoder:dift@{tiny_folder}",
        "teacher": f"encoder:dift-clean@{tiny_folder}",
        "dino": f"backbone:{root / 'dino'}",
        "robot-dino": f"backbone:{root / 'rdino' / 'backbone_ema'}",
        "resnet": f"policy:{root / 'resnet_policy'}",
    }


def _write_grid(path, rates: dict[str, dict[str, int]], episodes: int = 10, seeds=(0, 1)):
    """results.json with one cell per (arm, task, seed): successes given per (arm, task) and seed."""
    cells = [
        {"arm": arm, "task": task, "seed": s, "successes": k, "episodes": episodes, "rate": k / episodes,
         "ci95": [0.0, 1.0]}
        for arm, per_task in rates.items() for task, k in per_task.items() for s in seeds
    ]  # fmt: skip
    path.mkdir(parents=True, exist_ok=True)
    (path / "results.json").write_text(json.dumps({"cells": cells}))
    return path


def test_every_grid_backbone_runs_through_the_cli(grid_sources, tmp_path):
    out = tmp_path / "diag"
    specs = ",".join(f"{label}={spec}" for label, spec in grid_sources.items())
    assert main(["diagnose", "correspondence", "--encoders", specs, *CLI_TINY, "--out", str(out)]) == 0
    data = json.loads((out / "correspondence.json").read_text())
    assert list(data["encoders"]) == ["pixels", "random", *grid_sources]
    for name in grid_sources:
        assert {"pck@1", "pck@2", "pck@4"} <= set(data["encoders"][name]), name
    src = data["sources"]
    assert src["robot-dift"]["fused"] and src["robot-dino"]["fused"] and not src["dino"]["fused"]
    assert data["encoders"]["robot-dift"]["primary_map"] == "fused"
    assert data["encoders"]["dino"]["primary_map"] == "L11"
    assert data["encoders"]["dift"]["primary_map"] == "us6"
    assert data["encoders"]["resnet"]["primary_map"] == "res4" and src["resnet"]["readout_kind"] == "native"
    assert (
        src["dift"]["noise"]
        == {
            "seed": 0,
            "mode": "per-image",
            "key": src["dift"]["noise"]["key"],
        }
        and not src["teacher"]["stochastic"]
    )
    assert data["config"]["encoder_noise"] == "per-image" and data["config"]["extra"]["threads"] == 1

    # the same command again: the same numbers, raw DIFT's noise included
    again = tmp_path / "again"
    cmd = ["diagnose", "correspondence", "--encoders", f"dift={grid_sources['dift']}", *CLI_TINY]
    assert main([*cmd, "--out", str(again)]) == 0
    assert (
        json.loads((again / "correspondence.json").read_text())["encoders"]["dift"]
        == data["encoders"]["dift"]
    )

    # and the report against a (made-up) grid of these arms
    grid = _write_grid(tmp_path / "grid", {arm: {"button-press-v3": i} for i, arm in enumerate(grid_sources)})
    maps = [f"--map={arm}={arm}" for arm in grid_sources]
    assert main(["diagnose", "correlate", "--grid", str(grid), "--diagnostics", str(out), *maps]) == 0
    report = json.loads((out / "correlation.json").read_text())
    row = next(r for r in report["rows"] if r["kind"] == "correspondence" and r["metric"] == "pck@2")
    assert row["n"] == len(grid_sources) and row["p_method"] == "exact"
    assert "| correspondence | pck@2 |" in (out / "correlation.md").read_text()


@pytest.mark.slow
def test_all_kinds_on_every_grid_backbone(grid_sources, tmp_path):
    from robot_dift.diagnose import KINDS

    out = tmp_path / "diag"
    specs = ",".join(f"{label}={spec}" for label, spec in grid_sources.items())
    assert main(["diagnose", "all", "--encoders", specs, *CLI_TINY, "--out", str(out)]) == 0
    for kind in KINDS:
        data = json.loads((out / f"{kind}.json").read_text())
        assert set(grid_sources) <= set(data["encoders"]), kind
    attention = json.loads((out / "attention.json").read_text())["encoders"]
    assert any("no language-readout attention" in n for n in attention["resnet"]["notes"])
    caption = json.loads((out / "caption.json").read_text())["encoders"]
    assert "action_rel_change_wrong" in caption["resnet"]
    assert "| robot-dino |" in (out / "summary.md").read_text()


# ---------------------------------------------------------------------------- correlate, by hand


@pytest.fixture
def hand_case(tmp_path):
    """4 arms; on the diagnostics' task success ranks A < B < C < D; another task reverses A."""
    grid = _write_grid(
        tmp_path / "grid",
        {
            "A": {"button-press-v3": 1, "drawer-open-v3": 10},
            "B": {"button-press-v3": 4, "drawer-open-v3": 0},
            "C": {"button-press-v3": 6, "drawer-open-v3": 0},
            "D": {"button-press-v3": 9, "drawer-open-v3": 0},
        },
    )
    diag = tmp_path / "diag"
    diag.mkdir()

    def entry(**metrics):
        return {"primary_map": "fused", "maps": {"fused": metrics}, "tasks": {}, "notes": [], **metrics}

    config = {"tasks": ["button-press-v3"]}
    corr = {
        "a": entry(**{"pck@2": 0.2, "probe_error_mm": 9.0}),
        "b": entry(**{"pck@2": 0.5, "probe_error_mm": 6.0}),
        "c": entry(**{"pck@2": 0.3, "probe_error_mm": 4.0}),
        "d1": entry(**{"pck@2": 0.8, "probe_error_mm": 2.0}),
        "d2": entry(**{"pck@2": 0.6, "probe_error_mm": 2.0}),
    }
    (diag / "correspondence.json").write_text(
        json.dumps({"kind": "correspondence", "config": config, "encoders": corr})
    )
    pert = {k: entry(obj_change=v) for k, v in {"a": 0.1, "b": 0.2, "d1": 0.3}.items()}  # no "c"
    (diag / "perturbation.json").write_text(
        json.dumps({"kind": "perturbation", "config": config, "encoders": pert})
    )
    (diag / "summary.json").write_text("[1, 2]")  # not a diagnostic: skipped
    mapping = parse_mapping(["A=a", "B=b", "C=c", "D=d1", "D=d2"])
    return grid, diag, mapping


def test_correlate_hand_case(hand_case):
    grid, diag, mapping = hand_case
    assert mapping["D"] == ["d1", "d2"]
    cells = read_grid(grid)
    assert arm_success(cells, ["button-press-v3"])["D"] == {
        "successes": 18,
        "episodes": 20,
        "cells": 2,
        "tasks": ["button-press-v3"],
        "rate": 0.9,
    }
    report = correlate_grid(grid, diag, mapping)
    corr = report["kinds"]["correspondence"]["metrics"]
    # D's metric is the mean of its two sources (0.7); ranks (1, 3, 2, 4) vs (1, 2, 3, 4): rho 0.8
    assert corr["pck@2"]["values"]["D"] == pytest.approx(0.7)
    assert corr["pck@2"]["rho"] == pytest.approx(0.8) and corr["pck@2"]["n"] == 4
    assert corr["pck@2"]["p_value"] == pytest.approx(1 / 3) and corr["pck@2"]["note"] is None
    assert corr["probe_error_mm"]["rho"] == pytest.approx(-1.0)  # lower error, more success
    assert corr["probe_error_mm"]["p_value"] == pytest.approx(2 / 24)
    pert = report["kinds"]["perturbation"]["metrics"]["obj_change"]
    assert pert["n"] == 3 and pert["rho"] == pytest.approx(1.0) and "meaningless" in pert["note"]
    assert any("arm C" in n and "perturbation" in n for n in report["notes"])
    # over every cell A's drawer successes count: success ranks (4, 1, 2, 3) -> rho = 1 - 6 * 14 / 60
    every = correlate_grid(grid, diag, mapping, tasks="all")
    assert every["kinds"]["correspondence"]["metrics"]["pck@2"]["rho"] == pytest.approx(-0.4)


def test_correlate_errors_name_the_fix(hand_case, tmp_path):
    grid, diag, mapping = hand_case
    with pytest.raises(ValueError, match="arms \\['E'\\] are not in the grid"):
        correlate_grid(grid, diag, {**mapping, "E": ["a"]})
    with pytest.raises(ValueError, match="ARM=SOURCE"):
        parse_mapping(["A"])
    other = _write_grid(tmp_path / "other", {"A": {"peg-insert-side-v3": 1}})
    with pytest.raises(ValueError, match="--tasks all"):
        correlate_grid(other, diag, {"A": ["a"]})
    with pytest.raises(FileNotFoundError, match="no results.json \\(a comparison grid\\)"):
        correlate_grid(tmp_path, diag, mapping)
    assert (
        main(["diagnose", "correlate", "--grid", str(grid), "--diagnostics", str(diag), "--map", "Z=a"]) == 2
    )


def test_correlate_cli_writes_json_and_markdown(hand_case, tmp_path, capsys):
    grid, diag, _ = hand_case
    out = tmp_path / "report" / "corr.json"
    maps = ["--map", "A=a", "--map", "B=b", "--map", "C=c", "--map", "D=d1", "--map", "D=d2"]
    assert main(["diagnose", "correlate", "--grid", str(grid), "--diagnostics", str(diag), *maps,
                 "--out", str(out)]) == 0  # fmt: skip
    report = json.loads(out.read_text())
    assert {(r["kind"], r["metric"]) for r in report["rows"]} == {
        ("correspondence", "pck@2"),
        ("correspondence", "probe_error_mm"),
        ("perturbation", "obj_change"),
    }
    md = out.with_suffix(".md").read_text()
    assert "| correspondence | pck@2 | 0.800 | 0.333 | 4 |  |" in md and "meaningless" in md
    assert "D 0.900 (18/20)" in md and "| correspondence | pck@2 |" in capsys.readouterr().out
