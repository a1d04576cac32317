"""An encoder is one file and one registry line (issue 26 item 1).

A toy encoder registered from a test-only module (tests/toy_encoder.py) goes through Stage II, closed-loop
evaluation, a grid plan and a report, with no file of the package naming it; and no module outside
`encoders/` (and `bench/`, which times named rows) names a registry encoder in a string literal, so
what the rest of the package asks of an encoder is a field of its spec or a method of the encoder.
"""

from __future__ import annotations

import ast
import json
from pathlib import Path

import pytest
import toy_encoder

from robot_dift.encoders import ENCODERS, EncoderSpec, get_spec, register_encoder

PACKAGE = Path(__file__).resolve().parents[1] / "src" / "robot_dift"
NAMED_HERE = ("encoders", "bench")  # the registry and its encoders; the bench's named latency rows
TASK = "handle-press-v3"  # one of the experts' shortest episodes

# (module under src/robot_dift, literal) -> why the literal is not a registry encoder's name there
ALLOWED: dict[tuple[str, str], str] = {
    ("constants.py", "robot-dift"): "PROG, the command's own name, which the paper's encoder shares",
    ("vla/tower.py", "siglip"): "the SigLIP half of the VLA's dinosiglip tower (Prismatic's layout)",
    ("vla/model.py", "siglip"): "the saved VLA's folder for that half of its tower",
    ("quickstart.py", "robot-dift"): "the quickstart is one fixed experiment: its Stage I lane's encoder",
    ("quickstart.py", "resnet18-gn"): "the quickstart is one fixed experiment: its reference lane's encoder",
}


def encoder_literals(source: str, names) -> list[tuple[int, str]]:
    """(line, literal) of every string constant in `source` that equals a registry encoder name."""
    return [
        (node.lineno, node.value)
        for node in ast.walk(ast.parse(source))
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and node.value in names
    ]


def _modules() -> list[Path]:
    return [p for p in sorted(PACKAGE.rglob("*.py")) if p.relative_to(PACKAGE).parts[0] not in NAMED_HERE]


def test_no_module_outside_encoders_names_a_registry_encoder():
    found = []
    for path in _modules():
        rel = path.relative_to(PACKAGE).as_posix()
        for line, value in encoder_literals(path.read_text(), set(ENCODERS)):
            if (rel, value) not in ALLOWED:
                found.append(f"{rel}:{line} {value!r}")
    assert not found, (
        "registry encoder names outside encoders/ (declare what the code asks as an EncoderSpec field or "
        "an Encoder method instead): " + ", ".join(found)
    )
    stale = [key for key in ALLOWED if key not in _allowed_hits()]
    assert not stale, f"allowed literals that are gone, so strike them from ALLOWED: {stale}"


def _allowed_hits() -> set[tuple[str, str]]:
    return {
        (path.relative_to(PACKAGE).as_posix(), value)
        for path in _modules()
        for _, value in encoder_literals(path.read_text(), set(ENCODERS))
    }


def test_the_literal_check_catches_a_name_added_to_the_grid_plan():
    plan = (PACKAGE / "grid" / "plan.py").read_text()
    assert encoder_literals(plan, set(ENCODERS)) == []
    broken = plan + '\n\ndef _needs_dino(name):\n    return name == "dinov2"\n'
    line = len(broken.splitlines())
    assert encoder_literals(broken, set(ENCODERS)) == [(line, "dinov2")]
    assert ("grid/plan.py", "dinov2") not in ALLOWED


@pytest.fixture
def toy():
    spec = register_encoder(toy_encoder.SPEC)
    try:
        yield spec
    finally:
        ENCODERS.pop(spec.name)


def test_register_encoder_refuses_a_duplicate_and_a_config_that_does_not_serve_it(toy):
    assert get_spec(toy_encoder.NAME) is toy_encoder.SPEC
    with pytest.raises(ValueError, match="'toy-plugin' is already registered"):
        register_encoder(toy_encoder.SPEC)
    other = EncoderSpec(
        "toy-plugin-2", "x", "x", toy_encoder.ToyEncoder, toy_encoder.ToyConfig, paper={}, tiny={}
    )
    with pytest.raises(ValueError, match="ToyConfig serves \\('toy-plugin',\\); add 'toy-plugin-2'"):
        register_encoder(other)
    with pytest.raises(TypeError, match="takes an EncoderSpec, got dict"):
        register_encoder({"name": "x"})
    assert "toy-plugin-2" not in ENCODERS


def _toml(data: dict) -> str:
    lines = [f"{k} = {json.dumps(v)}" for k, v in data.items() if not isinstance(v, (dict, list))]
    lines += [f"seeds = {json.dumps(data['seeds'])}"]
    for section, fields in data.items():
        if isinstance(fields, dict):
            lines += [f"[{section}]", *(f"{k} = {json.dumps(v)}" for k, v in fields.items())]
    for arm in data["arms"]:
        lines += ["[[arms]]", *(f"{k} = {json.dumps(v)}" for k, v in arm.items())]
    return "\n".join(lines) + "\n"


@pytest.mark.heavy  # a grid's demos, Stage II and evaluation, in tiny: ~1 min under load 5 (2 cores)
def test_a_registered_toy_encoder_trains_evaluates_plans_and_reports(toy, tmp_path, capsys):
    from robot_dift.cli import main
    from robot_dift.grid.jobs import KINDS
    from robot_dift.grid.plan import GridPlan
    from robot_dift.grid.report import write_report
    from robot_dift.grid.spec import load_spec

    # nothing in the package knows it: the registry line above is all
    assert not [p for p in PACKAGE.rglob("*.py") if toy_encoder.NAME in p.read_text()]
    data = {
        "name": "toy-grid",
        "reference": "toy",
        "seeds": [0],
        "tasks": {"target": [TASK]},
        "data": {"image_size": 32, "pretrain_episodes": 1, "target_episodes": 1},
        "budgets": {"stage2_steps": 2, "stage2_batch": 4, "ddim_steps": 2},
        "eval": {"episodes": 2, "max_steps": 12, "batch_episodes": 2},
        "arms": [{"name": "toy", "encoder": toy_encoder.NAME}],
    }
    spec_file = tmp_path / "toy.toml"
    spec_file.write_text(_toml(data))
    root = tmp_path / "root"
    # the plan, through the command a user runs
    assert main(["grid", "--spec", str(spec_file), "--out", str(root), "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "arms (1): toy" in out and "train       1 jobs" in out and "eval        1 jobs" in out
    plan = GridPlan(load_spec(spec_file), root)
    (train,) = [j for j in plan.jobs.values() if j.kind == "train"]
    assert train.params["encoder"] == toy_encoder.NAME and train.params["stage"] == "stage2"
    assert train.params["encoder_fields"] == {"input_size": 32}  # input_follows_frames
    # every job of the plan, in order, as the grid's runner runs them: demos, Stage II, evaluation
    kinds = []
    for job in plan.pending():
        assert all(plan.jobs[d].done(root) for d in job.deps), job.name
        KINDS[job.kind].run(job.params, job.out(root))
        assert job.done(root), job.name
        kinds.append(job.kind)
    assert kinds == ["demos", "train", "eval"]
    saved = json.loads((train.out(root) / "policy" / "policy_config.json").read_text())
    assert saved["encoder"]["name"] == toy_encoder.NAME and saved["freeze_encoder"] is True
    result = write_report(plan)
    assert not result["missing_cells"] and result["arms"]["toy"]["encoder"] == toy_encoder.NAME
    (cell,) = result["cells"]
    assert (cell["arm"], cell["task"], cell["episodes"]) == ("toy", TASK, 2)
    assert result["arms"]["toy"]["average"] == cell["rate"]
    assert "toy" in (root / "reports" / "toy-grid" / "results.md").read_text()
