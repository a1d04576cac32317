"""The grid's typed job boundary: a job's parameters are the config its command resolves, read back
as that config; every field names the job; the committed cells keep their names; a renamed spelling
is refused."""

import json

import pytest
from helpers import COMMITTED_RUN as RUN
from helpers import COMMITTED_RUN_SPECS, REPO

from robot_dift.grid import plan as plan_module
from robot_dift.grid.jobs import KINDS, EvalJob, job_hash_material
from robot_dift.grid.plan import GridPlan
from robot_dift.grid.spec import SpecError, load_spec, parse_spec
from robot_dift.latent.distill import LatentDistillConfig
from robot_dift.presets import TrainRecipe
from robot_dift.sim.demos import DemoConfig
from robot_dift.teacher.diffusion import TeacherConfig
from robot_dift.teacher.encoder import EncoderPretrainConfig

CELLS = REPO / "docs" / "measured" / "grid" / "cells"


def _read_back(job):
    """A job's parameters as its runner reads them: the config class of its kind."""
    params = json.loads(json.dumps(job.params))  # what JOB.json holds
    if job.kind == "demos":
        return DemoConfig(**params)
    if job.kind in ("teacher", "dino"):
        klass = TeacherConfig if job.kind == "teacher" else EncoderPretrainConfig
        return klass.from_dict({k: v for k, v in params.items() if k != "datasets"})
    if job.kind == "latent":
        return LatentDistillConfig.from_dict(params)
    if job.kind == "train":
        return TrainRecipe.from_dict({k: v for k, v in params.items() if k != "export"})
    return EvalJob.from_dict(params)


def test_every_job_reads_back_as_its_config(tmp_path):
    kinds = set()
    for name in ("cpu-table1", "cpu-table2"):
        plan = GridPlan(load_spec(name), tmp_path)
        for job in plan.jobs.values():
            config = _read_back(job)
            kinds.add(job.kind)
            if job.kind == "teacher":  # the recipe that was a constant of the job runner is its config
                assert (config.vae_batch_size, config.vae_time_fraction) == (8, 0.3)
                assert (config.warmup_steps, config.frame_stride) == (5, 2)
            if job.kind == "train":
                assert config.to_dict() | {"export": job.params["export"]} == job.params
    assert kinds == {"demos", "teacher", "dino", "latent", "train", "eval"}


def test_a_recipe_field_names_another_job(tmp_path, monkeypatch):
    spec = load_spec("cpu-table1")
    before = set(GridPlan(spec, tmp_path).jobs)
    monkeypatch.setattr(plan_module, "TEACHER_RECIPE", {**plan_module.TEACHER_RECIPE, "warmup_steps": 6})
    after = set(GridPlan(spec, tmp_path).jobs)
    changed = before - after
    assert any(n.startswith("standins/teacher-") for n in changed)
    # the jobs downstream of the teacher are other jobs too; the DINO arm's are not
    assert any(n.startswith("eval/robot-dift-") for n in changed)
    assert not any(n.startswith(("eval/dino-", "standins/dino-", "demos/")) for n in changed)


def test_a_field_outside_the_old_hash_enters_it_once_it_differs():
    params = {"datasets": ["d.hdf5"], **TeacherConfig(frame_stride=2, vae_batch_size=8).to_dict()}
    plain = job_hash_material("teacher", params)
    assert "frame_stride" not in plain and "datasets" in plain  # at the committed cells' value
    moved = job_hash_material("teacher", {**params, "frame_stride": 3})
    assert moved["frame_stride"] == 3 and moved != plain
    assert set(KINDS) >= {"demos", "teacher", "dino", "latent", "train", "eval"}


def test_the_teacher_precision_is_pinned_for_this_cpu_and_names_the_teacher(tmp_path, cpu_bf16):
    """ "auto" is resolved when the plan is made; a bf16 teacher and an fp32 one are two jobs, and only
    the arms built on the teacher follow it (the archived cells' teacher ran its VAE in bf16)."""
    spec = load_spec("cpu-table1")

    def teacher_of(plan):
        (job,) = [j for j in plan.jobs.values() if j.kind == "teacher"]
        return job

    cpu_bf16(True)
    amx = GridPlan(spec, tmp_path)
    cpu_bf16(False)
    avx2 = GridPlan(spec, tmp_path)
    assert (teacher_of(amx).params["vae_precision"], teacher_of(avx2).params["vae_precision"]) == (
        "bf16",
        "fp32",
    )
    assert teacher_of(amx).params["unet_precision"] == teacher_of(avx2).params["unet_precision"] == "fp32"
    assert "vae_precision" not in job_hash_material("teacher", teacher_of(amx).params)  # the v1 value
    changed = set(amx.jobs) ^ set(avx2.jobs)
    assert teacher_of(amx).name in changed and teacher_of(avx2).name in changed
    assert any(n.startswith("eval/robot-dift-") for n in changed)
    assert not any(
        n.startswith(("eval/dino-", "eval/resnet18-gn-", "standins/dino-", "demos/")) for n in changed
    )
    # asked for explicitly, bf16 is the archived cells' teacher on any CPU (emulated where not native)
    forced = parse_spec({**_toml_dict("cpu-table1"), "standins": {**_toml_dict("cpu-table1")["standins"],
                                                                  "teacher_vae_precision": "bf16"}})  # fmt: skip
    assert set(GridPlan(forced, tmp_path).jobs) == set(amx.jobs)
    with pytest.raises(SpecError, match="teacher_vae_precision='fp16'.*allowed: auto, fp32, bf16"):
        parse_spec({**_toml_dict("cpu-table1"), "standins": {"teacher_vae_precision": "fp16"}})


def _toml_dict(name: str) -> dict:
    import tomllib

    from robot_dift.grid.spec import SPECS_DIR

    return tomllib.loads((SPECS_DIR / f"{name}.toml").read_text())


@pytest.mark.skipif(not CELLS.is_dir(), reason="the committed grid archive is not in this checkout")
def test_the_committed_cells_restore_with_their_numbers(tmp_path, archived_cpu, cpu_bf16):
    """The 135 committed cells of the 2026-12-21 run keep their names: every one restores into a fresh
    root, and the report rebuilt from them counts what the committed report counts; every later archived
    cell (cpu-calibrate's reference arms) restores under the spec that made it. That run's teacher ran
    its VAE in bf16 on a CPU with AMX: the plan is made as there."""
    from robot_dift.grid.archive import restorable, restore_cells
    from robot_dift.grid.plan import UnionPlan
    from robot_dift.grid.report import collect

    # the run's specs as they stood (the shipped ones moved to another regime on 2026-12-25)
    plans = [GridPlan(load_spec(path), tmp_path) for path in COMMITTED_RUN_SPECS.values()]
    union = UnionPlan(plans)
    archived = {str(f.parent.relative_to(CELLS)) for f in CELLS.glob("eval/*/*/*/results.json")}
    of_the_run = {j.name for j in restorable(union, CELLS)}  # (a spec may have gained arms since)
    assert len(of_the_run) == 135
    # no archived cell is an orphan: each restores under a committed spec, planned on the CPU that made it
    # (the cells of 2026-12-25 on, on an AVX2-only CPU: their teacher is an fp32 one)
    # the CPU specs that ship, and every spec committed beside a run's results (sub-specs, pilots)
    later = (
        "cpu-table1", "cpu-table2", "cpu-calibrate", "cpu-vla",
        *sorted((REPO / "docs" / "measured" / "grid").glob("*/*.toml")),
    )  # fmt: skip
    named = set()
    for native_bf16 in (True, False):
        cpu_bf16(native_bf16)
        specs = [load_spec(s) for s in later]
        named |= {j.name for j in restorable(UnionPlan([GridPlan(s, tmp_path) for s in specs]), CELLS)}
    assert named >= archived, sorted(archived - named)[:5]
    cpu_bf16(True)
    restore_cells(union, CELLS)
    key = ("arm", "task", "seed", "successes", "episodes")
    for plan in plans:
        committed = json.loads((RUN / plan.spec.name / "results.json").read_text())["cells"]
        rebuilt = [
            c for c in collect(plan, resamples=100)["cells"] if c["arm"] in {c["arm"] for c in committed}
        ]
        assert sorted(tuple(c[k] for k in key) for c in rebuilt) == sorted(
            tuple(c[k] for k in key) for c in committed
        )


def test_the_old_no_alignment_spelling_is_refused_naming_the_new_one():
    from robot_dift.distill.manifold import DistillConfig

    with pytest.raises(ValueError, match="lambda_mode='none' is now 'no-align'"):
        DistillConfig(lambda_mode="none")
    assert not DistillConfig(lambda_mode="no-align").enabled


def test_the_cli_refuses_the_old_spelling_on_one_line(capsys):
    from robot_dift.cli import main

    with pytest.raises(SystemExit) as exit_info:
        main(["train", "stage1", "--lambda-mode", "none", "--data", "d.hdf5", "--out", "o"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "is now 'no-align'" in err


def test_a_spec_without_stage1_and_one_without_alignment():
    arms = [
        {"name": "clean", "encoder": "dift-clean"},  # stage1 = "none": no Stage I
        {"name": "na", "encoder": "robot-dift", "stage1": "no-align"},  # Stage I, no alignment
    ]
    data = {
        "name": "t",
        "arms": arms,
        "tasks": {"target": ["button-press-topdown-v3"], "pretrain": ["reach-v3"]},
    }
    spec = parse_spec(data)
    assert [a.stage1 for a in spec.arms] == ["none", "no-align"]
    with pytest.raises(SpecError, match="stage1"):
        parse_spec({**data, "arms": [{"name": "x", "encoder": "robot-dift", "stage1": "no-alignment"}]})
