"""The comparison grid: statistics against hand-computed cases, spec errors before any work, and a tiny
grid run end to end (slow) that resumes without recomputing and recomputes only a deleted cell."""

import dataclasses
import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from helpers import COMMITTED_RUN_SPECS

from robot_dift.grid.plan import _EST_STANDIN_SETUP_S, GridPlan
from robot_dift.grid.spec import SpecError, load_spec, parse_spec
from robot_dift.grid.stats import paired_bootstrap, wilson

OLD_TABLE1 = COMMITTED_RUN_SPECS["cpu-table1"]  # where the shipped spec follows the current regime


def test_wilson_hand_computed():
    lo, hi = wilson(12, 20)
    assert (round(lo, 3), round(hi, 3)) == (0.387, 0.781)
    assert wilson(0, 10) == (0.0, pytest.approx(0.2775, abs=1e-4))
    assert wilson(10, 10)[1] == 1.0 and wilson(10, 10)[0] == pytest.approx(0.7225, abs=1e-4)
    assert wilson(0, 0) == (0.0, 1.0)
    with pytest.raises(ValueError, match="successes <= n"):
        wilson(3, 2)


def test_paired_bootstrap_cases():
    ones, zeros = np.ones((3, 40)), np.zeros((3, 40))
    d = paired_bootstrap(ones, zeros, resamples=500)
    assert d["diff"] == 1.0 and d["ci95"] == [1.0, 1.0] and d["excludes_zero"]
    same = paired_bootstrap(ones, ones, resamples=500)
    assert same["diff"] == 0.0 and same["ci95"] == [0.0, 0.0] and not same["excludes_zero"]
    # a by-hand reference: resample (seed, layout) indices with the same generator, average, take quantiles
    rng = np.random.default_rng(1)
    a = rng.random((3, 20)) < 0.6
    b = rng.random((3, 20)) < 0.4
    got = paired_bootstrap(a, b, resamples=2000, seed=7)
    g = np.random.default_rng(7)
    seeds = g.integers(0, 3, size=(2000, 3))
    layouts = g.integers(0, 20, size=(2000, 20))
    diff = a.astype(float) - b
    boot = [diff[np.ix_(seeds[r], layouts[r])].mean() for r in range(2000)]
    assert got["diff"] == pytest.approx(diff.mean())
    assert got["ci95"] == pytest.approx(list(np.quantile(boot, [0.025, 0.975])))
    # stratified: each task keeps its share of layouts in every resample
    strata = np.array(["a"] * 10 + ["b"] * 10)
    st = paired_bootstrap(a, b, resamples=500, strata=strata)
    assert st["ci95"][0] <= st["diff"] <= st["ci95"][1]
    with pytest.raises(ValueError, match="one shape"):
        paired_bootstrap(ones, np.ones((2, 40)))


BASE = {
    "name": "t",
    "seeds": [0, 1],
    "reference": "resnet",
    "tasks": {"target": ["handle-press-v3"]},
    "arms": [
        {"name": "resnet", "encoder": "resnet18-gn", "readout": "native", "encoder_options": {"width": 16}},
        {"name": "clip", "encoder": "clip"},
    ],
}


def _spec(**changes):
    return {**json.loads(json.dumps(BASE)), **changes}


def test_spec_errors_name_the_field_before_any_work():
    cases = [
        (
            {"arms": [{"name": "x", "encoder": "dinov9"}]},
            "arms\\[0\\] \\(x\\).encoder: unknown encoder 'dinov9'",
        ),
        ({"tasks": {"target": ["peg-insert-sid-v3"]}}, "tasks.*peg-insert-sid-v3"),
        (
            {"arms": [{"name": "x", "encoder": "clip", "readout": "spatial"}]},
            "arms\\[0\\] \\(x\\).readout: 'spatial'",
        ),
        ({"arms": [{"name": "x", "encoder": "clip", "stage1": "anneal"}]}, "encoder 'clip' has no Teacher"),
        (
            {"arms": [{"name": "x", "encoder": "dift", "readout": "single"}]},
            "maps: readout 'single' reads exactly one",
        ),
        (
            {"arms": [{"name": "x", "encoder": "dift", "encoder_options": {"ensembel_size": 8}}]},
            "did you mean 'ensemble_size'",
        ),
        ({"arms": [{"name": "x", "encoder": "robot-dift"}]}, "adapted in Stage I"),
        ({"reference": "nope"}, "reference: 'nope' is not an arm"),
        (
            {"budgets": {"stage2_step": 5}},
            "budgets: unknown field 'stage2_step' \\(did you mean 'stage2_steps'\\?\\)",
        ),
        ({"tasks": {"target": ["handle-press-v3"], "pretrain": ["handle-press-v3"]}}, "disjoint"),
        ({"budgets": {"stage1_budget_s": -5}}, "budgets: stage1_budget_s=-5 must be a positive number"),
        ({"budgets": {"finetune_budget_s": "10 min"}}, "finetune_budget_s='10 min'.*\"none\""),
    ]
    for changes, match in cases:
        with pytest.raises(SpecError, match=match):
            parse_spec(_spec(**changes))


def test_budgets_are_steps_only_unless_a_spec_sets_a_cap():
    assert parse_spec(_spec()).budgets.stage1_budget_s is None
    assert parse_spec(_spec(budgets={"stage1_budget_s": "none"})).budgets.stage1_budget_s is None
    assert parse_spec(_spec(budgets={"stage1_budget_s": 90})).budgets.stage1_budget_s == 90
    for name in ("table1", "table2", "table2b", "cpu-table1", "cpu-table2"):  # steps-matched Stage I
        assert load_spec(name).budgets.stage1_budget_s is None, name
    for name in ("cpu-table1", "cpu-table2"):  # stand-ins and fine-tuning by steps: a rebuilt one is the same
        st, b = load_spec(name).standins, load_spec(name).budgets
        assert None not in (st.teacher_vae_steps, st.teacher_unet_steps, st.dino_steps, st.latent_steps), name
        assert st.teacher_budget_s is st.dino_budget_s is st.latent_budget_s is None, name  # no caps
        assert b.finetune_steps is not None and b.finetune_budget_s is None, name
    with pytest.raises(SpecError, match="teacher_vae_steps and teacher_unet_steps go together"):
        parse_spec(_spec(standins={"teacher_vae_steps": 10}))
    with pytest.raises(SpecError, match="the dino stand-in needs a step count or dino_budget_s"):
        parse_spec(_spec(standins={"dino_budget_s": "none"}))
    with pytest.raises(SpecError, match="latent_steps=-1 must be a positive integer"):
        parse_spec(_spec(standins={"latent_steps": -1}))


def test_job_names_do_not_depend_on_the_root(tmp_path):
    spec = load_spec("cpu-table2")
    a, b = GridPlan(spec, tmp_path / "a"), GridPlan(spec, "runs/grid")
    assert list(a.jobs) == list(b.jobs)
    job = next(j for j in a.jobs.values() if j.kind == "eval")
    assert job.params["policy"].startswith(str(tmp_path / "a"))  # the job itself runs in its root


def test_shipped_specs_parse_and_plan(tmp_path):
    for name in ("cpu-pilot", "cpu-table1", "cpu-table2", "table1", "table2", "table2b"):
        spec = load_spec(name)
        plan = GridPlan(spec, tmp_path / name)
        evals = [j for j in plan.jobs.values() if j.kind == "eval"]
        assert len(evals) == len(spec.arms) * len(spec.seeds) * len(spec.target_tasks), name
    t1, t2 = (
        GridPlan(load_spec("cpu-table1"), tmp_path / "shared"),
        GridPlan(load_spec("cpu-table2"), tmp_path / "shared"),
    )
    shared = set(t1.jobs) & set(t2.jobs)
    assert any(n.startswith("train/robot-dift-") for n in shared)  # the common arm is trained once
    assert any(n.startswith("stage1/") for n in shared) and any(n.startswith("standins/") for n in shared)


def test_specs_sharing_a_root_keep_one_report_each(tmp_path):
    from robot_dift.grid.report import report_dir, write_report

    plans = [GridPlan(load_spec(name), tmp_path) for name in ("cpu-table1", "cpu-table2")]
    for plan in plans:
        write_report(plan)  # nothing has run: every cell is listed as missing, not an error
    for plan in plans:
        result = json.loads((report_dir(plan) / "results.json").read_text())
        assert result["grid"] == plan.spec.name
        assert {a for a in result["arms"]} == {a.name for a in plan.spec.arms}
        assert (report_dir(plan) / "forest.png").is_file()


def test_latency_column_reads_each_arms_bench_row(tmp_path):
    from robot_dift.grid.report import latency_row, read_latency

    assert latency_row("dift", {"ensemble_size": 8}) == "dift_n8"
    assert latency_row("robot-dift", {}) == latency_row("dift-clean", {}) == "robot_dift"
    assert latency_row("robot-dift", {"latent_encoder": "tiny"}) == "robot_dift_tiny_latents"
    assert latency_row("resnet18-gn", {"width": 64}) == "resnet18_gn"
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    rec = lambda model, views, ms: {"model": model, "views": views, "median_ms": ms}  # noqa: E731
    a.write_text(json.dumps({"records": [rec("robot_dift", 2, 900.0), rec("robot_dift", 1, 10.0)]}))
    b.write_text(json.dumps({"records": [rec("robot_dift", 2, 800.0), rec("resnet18_gn", 2, None)]}))
    assert read_latency([str(a), str(b)]) == {"robot_dift": 800.0}  # 2 views, the best over files
    one_thread = {"config": {"threads": 1, "device": "cpu"}}
    a.write_text(
        json.dumps({**one_thread, "records": [{**rec("dinov2_b14", 2, 400.0), "cpu_median_ms": 210.0}]})
    )
    assert read_latency(str(a)) == {"dinov2_b14": 210.0}  # 1 thread on a shared CPU: its own CPU time
    assert read_latency(None) is None
    a.write_text("[]")
    with pytest.raises(ValueError, match="not a `robot-dift bench latency` JSON"):
        read_latency(str(a))


def test_several_specs_run_as_one_seed_major_plan(tmp_path):
    from robot_dift.grid.plan import UnionPlan, _seed_rank

    t1, t2 = (GridPlan(load_spec(n), tmp_path) for n in ("cpu-table1", "cpu-table2"))
    union = UnionPlan([t1, t2])
    assert set(union.jobs) == set(t1.jobs) | set(t2.jobs)  # the shared arm's jobs once
    assert t1.spec.seeds == t2.spec.seeds
    ranks = [_seed_rank(n, list(t1.spec.seeds)) for n in union.jobs]
    assert ranks == sorted(ranks)  # prerequisites, then every spec's seed 0, then seed 1, ...
    first_seed1 = ranks.index(1)
    assert {n for n in list(union.jobs)[:first_seed1] if n.startswith("eval/")} >= {
        n for n in t2.jobs if n.startswith("eval/") and "/seed0/" in n
    }
    for name, job in union.jobs.items():  # every dependency is in the plan
        assert all(d in union.jobs for d in job.deps), name
    with pytest.raises(ValueError, match="share one root"):
        UnionPlan([t1, GridPlan(load_spec("cpu-table2"), tmp_path / "other")])


def test_seeds_subset_plans_only_those_seeds_with_the_same_job_names(tmp_path):
    import dataclasses

    from robot_dift.grid.cli import parse_seeds

    spec = load_spec("cpu-table2")
    assert parse_seeds(None, spec.seeds) == spec.seeds
    assert parse_seeds("2,0", spec.seeds) == (2, 0)
    for bad in ("5", "0,0", "x", ""):
        with pytest.raises(ValueError, match="--seeds"):
            parse_seeds(bad, spec.seeds)
    full = GridPlan(spec, tmp_path)
    first = GridPlan(dataclasses.replace(spec, seeds=(0,)), tmp_path)
    assert set(first.jobs) < set(full.jobs)  # a subset run shares the full run's records
    per_seed = {n for n in full.jobs if "/seed" in n}
    assert {n for n in first.jobs if "/seed" in n} == {
        n for n in per_seed if n.endswith("/seed0") or "/seed0/" in n
    }


TINY = {
    "data": {"image_size": 32, "pretrain_episodes": 1, "target_episodes": 2},
    "budgets": {"stage2_steps": 2, "stage2_batch": 4, "stage2_budget_s": None, "ddim_steps": 2},
    "eval": {"episodes": 3, "max_steps": 16, "batch_episodes": 3},
}


@pytest.mark.slow
def test_tiny_grid_end_to_end_resumes_and_recomputes_only_a_deleted_cell(tmp_path, capsys):
    from robot_dift.cli import main

    spec_file = tmp_path / "tiny.toml"
    spec = _spec(**TINY)
    lines = [f'name = "{spec["name"]}"', f"seeds = {spec['seeds']}", f'reference = "{spec["reference"]}"']
    lines += ["[tasks]", 'target = ["handle-press-v3"]']
    for section in ("data", "budgets", "eval"):
        lines.append(f"[{section}]")
        lines += [f"{k} = {json.dumps(v)}" for k, v in spec[section].items() if v is not None]
    for arm in spec["arms"]:
        lines.append("[[arms]]")
        for k, v in arm.items():
            lines.append(
                f"{k} = {json.dumps(v)}" if not isinstance(v, dict) else f"{k} = {{ width = {v['width']} }}"
            )
    spec_file.write_text("\n".join(lines) + "\n")
    root = tmp_path / "root"
    assert main(["grid", "--spec", str(spec_file), "--out", str(root)]) == 0
    reports = root / "reports" / spec["name"]
    result = json.loads((reports / "results.json").read_text())
    assert len(result["cells"]) == 2 * 2 * 1 and not result["missing_cells"]
    for cell in result["cells"]:
        assert cell["episodes"] == 3 and cell["ci95"][0] <= cell["rate"] <= cell["ci95"][1]
    assert result["arms"]["clip"]["vs_reference"]["seeds"] == 2
    assert (
        "Table 2 layout" in (reports / "results.md").read_text()
        and (reports / "forest.png").stat().st_size > 0
    )
    timings = json.loads((root / "timings.json").read_text())  # every job's wall time and machine load
    assert {t["kind"] for t in timings.values()} == {"demos", "train", "eval"}
    assert all(t["wall_s"] > 0 and t["cpu_count"] == os.cpu_count() for t in timings.values())
    capsys.readouterr()
    # a re-run recomputes nothing
    assert main(["grid", "--spec", str(spec_file), "--out", str(root)]) == 0
    assert "0 to run" in capsys.readouterr().out
    # deleting one cell's records recomputes only that cell
    cell = next((root / "eval").glob("clip-*/seed1/handle-press-v3"))
    shutil.rmtree(cell)
    assert main(["grid", "--spec", str(spec_file), "--out", str(root)]) == 0
    out = capsys.readouterr().out
    assert "1 to run" in out and f"start eval/{cell.relative_to(root / 'eval').as_posix()}" in out
    assert main(["grid", "--spec", str(spec_file), "--out", str(root), "--report"]) == 0
    # an archive of the cells: a new root restores them and runs nothing, not even the training
    archive = tmp_path / "cells"
    assert (
        main(["grid", "--spec", str(spec_file), "--out", str(root), "--report", "--archive", str(archive)])
        == 0
    )
    capsys.readouterr()
    fresh = tmp_path / "fresh"
    assert main(["grid", "--spec", str(spec_file), "--out", str(fresh), "--archive", str(archive)]) == 0
    out = capsys.readouterr().out
    assert "restored 4 cell(s)" in out and "0 to run" in out and "start " not in out
    again = json.loads((fresh / "reports" / spec["name"] / "results.json").read_text())
    assert again["cells"] == json.loads((reports / "results.json").read_text())["cells"]


def test_a_partial_grid_reports_how_many_seeds_each_row_counts():
    from robot_dift.grid.report import markdown

    cell = {"arm": "a", "task": "button-press-topdown-v3", "seeds": 1, "rate": 0.5, "ci95": [0.3, 0.7]}
    arm = {"encoder": "e", "readout": "s2fpn", "stage1": "none", "training": "stage2"}
    result = {
        "grid": "g",
        "seeds": [0, 1, 2],
        "episodes_per_cell": 50,
        "reference": "a",
        "tasks": ["button-press-topdown-v3"],
        "arm_task": [cell],
        "arms": {
            "a": {**arm, "average": 0.5, "contact_sensitive_average": 0.5},
            "b": {**arm, "average": None, "contact_sensitive_average": None, "vs_reference": {"seeds": 0}},
        },
        "missing_cells": [{"arm": "b", "task": "button-press-topdown-v3", "seed": s} for s in range(3)],
    }
    text = markdown(result)
    assert "| seeds counted | 1 | 0 |" in text
    assert "| b | e | s2fpn | none | stage2 | 0 | - |" in text
    assert "3 cells not complete yet" in text


def _fake_cell(root, job, successes, settings=None):
    """A finished evaluation as `evaluate` leaves it: records, the settings they were made with, results."""
    out = job.out(root)
    out.mkdir(parents=True, exist_ok=True)
    n, task = job.params["episodes"], job.params["task"]
    lines = [json.dumps({"task": task, "episode": i, "success": i < successes}) for i in range(n)]
    (out / "episodes.jsonl").write_text("\n".join(lines) + "\n")
    keys = {k: job.params[k] for k in ("seed", "max_steps", "policy_name")}
    (out / "eval_config.json").write_text(json.dumps({**keys, **(settings or {})}))
    (out / "results.json").write_text(json.dumps({"complete": True, "episodes_found": n}))


def _arm_cells(plan, arm, seed):
    return [
        j for j in plan.jobs.values() if j.kind == "eval" and j.cells[0][0] == arm and j.cells[0][2] == seed
    ]


def test_pending_skips_training_that_only_finished_cells_need(tmp_path):
    plan = GridPlan(load_spec("cpu-table1"), tmp_path)
    everything = {j.name for j in plan.pending()}
    assert everything == set(plan.jobs)  # an empty root: every job
    cells = _arm_cells(plan, "robot-dift", 0)
    train = plan.jobs[cells[0].deps[0]]
    stage1 = next(d for d in train.deps if d.startswith("stage1/"))
    for job in cells:
        _fake_cell(tmp_path, job, 10)
    todo = {j.name for j in plan.pending()}
    assert todo == everything - {j.name for j in cells} - {train.name, stage1}  # no checkpoint needed
    assert any(n.startswith("demos/") for n in todo)  # other arms still need the demonstrations
    shutil.rmtree(cells[0].out(tmp_path))
    assert {cells[0].name, train.name, stage1} <= {j.name for j in plan.pending()}  # a lost cell retrains
    assert {j.name for j in plan.pending(assume_done=frozenset({cells[0].name}))} == todo


def test_archive_saves_restores_and_refuses_a_cell_that_does_not_match(tmp_path, capsys):
    from robot_dift.grid.archive import ArchiveError, restorable, restore_cells, save_cells
    from robot_dift.grid.report import collect

    spec = load_spec("cpu-table1")
    old, new, archive = (GridPlan(spec, tmp_path / n) for n in ("old", "new", "archive"))
    cells = _arm_cells(old, "robot-dift", 0) + _arm_cells(old, "dino", 1)
    for k, job in enumerate(cells):
        _fake_cell(old.root, job, 5 + k)
    (old.root / "timings.json").write_text(json.dumps({cells[0].name: {"wall_s": 3.0}, "not/a/job": {}}))
    assert {j.name for j in save_cells(old, archive.root)} == {j.name for j in cells}
    assert save_cells(old, archive.root) == []  # the archive has them: nothing rewritten
    assert json.loads((archive.root / "timings.json").read_text()) == {cells[0].name: {"wall_s": 3.0}}
    assert {j.name for j in restorable(new, archive.root)} == {j.name for j in cells}
    assert {j.name for j in restore_cells(new, archive.root)} == {j.name for j in cells}
    assert restorable(new, archive.root) == []  # the root has them now
    assert all(j.done(new.root) for j in cells)
    assert collect(new)["cells"] == collect(old)["cells"] and len(collect(new)["cells"]) == 6
    restored = {cells[0].name: {"wall_s": 3.0, "restored": True}}
    assert json.loads((new.root / "timings.json").read_text()) == restored
    # a root's cell that came out otherwise never replaces the archived copy; it is reported
    _fake_cell(old.root, cells[0], 1)
    assert save_cells(old, archive.root) == []
    assert f"{cells[0].name} in {old.root} differs" in capsys.readouterr().err
    assert collect(new)["cells"][0]["successes"] == 5
    # the archived cell must match its job: settings and episode count, else it is refused by name
    fresh = GridPlan(spec, tmp_path / "fresh")
    _fake_cell(archive.root, cells[1], 5, settings={"max_steps": 7})
    with pytest.raises(ArchiveError, match=r"max_steps: archived 7 vs spec 250"):
        restorable(fresh, archive.root)
    _fake_cell(archive.root, cells[1], 5)
    results = cells[1].out(archive.root) / "results.json"
    results.write_text(json.dumps({"complete": True, "episodes_found": 49}))
    assert cells[1].name not in {j.name for j in restorable(fresh, archive.root)}  # incomplete: not a cell
    (cells[1].out(archive.root) / "eval_config.json").unlink()
    results.write_text(json.dumps({"complete": True, "episodes_found": 50}))
    with pytest.raises(ArchiveError, match="lacks eval_config.json"):
        restorable(fresh, archive.root)


def test_a_save_waits_for_another_save_into_the_same_archive(tmp_path):
    """A running grid and a `--report --archive` beside it both rewrite the archive's timings.json:
    the second save waits for the first instead of overwriting its records."""
    import threading

    from robot_dift.grid.archive import archive_lock, save_cells

    spec = load_spec("cpu-table1")
    root, archive = GridPlan(spec, tmp_path / "root"), tmp_path / "archive"
    cells = _arm_cells(root, "robot-dift", 0)
    for job in cells:
        _fake_cell(root.root, job, 10)
    (root.root / "timings.json").write_text(json.dumps({cells[0].name: {"wall_s": 3.0}}))
    saved = []
    with archive_lock(archive):  # another process's save, half done
        (archive / "timings.json").write_text(json.dumps({"other/job": {"wall_s": 1.0}}))
        saver = threading.Thread(target=lambda: saved.extend(save_cells(root, archive)))
        saver.start()
        saver.join(timeout=0.5)
        assert saver.is_alive() and saved == []  # waiting on the lock, nothing written yet
        timings = json.loads((archive / "timings.json").read_text())
        (archive / "timings.json").write_text(json.dumps({**timings, "late/job": {"wall_s": 2.0}}))
    saver.join(timeout=30)
    assert not saver.is_alive() and {j.name for j in saved} == {j.name for j in cells}
    assert set(json.loads((archive / "timings.json").read_text())) == {"other/job", "late/job", cells[0].name}


def test_archive_keeps_a_jobs_first_record_and_reports_a_rerun_with_other_weights(tmp_path, capsys):
    from robot_dift.grid.archive import restore_cells, save_cells

    spec = load_spec("cpu-table1")
    old, new, archive = (GridPlan(spec, tmp_path / n) for n in ("old", "new", "archive"))
    cells = _arm_cells(old, "dino", 0)
    for job in cells:
        _fake_cell(old.root, job, 20)
    teacher = next(n for n in old.jobs if n.startswith("standins/teacher"))
    first = {"wall_s": 900.0, "finished_at": "2026-12-21 13:07:08"}  # from before digests
    (old.root / "timings.json").write_text(json.dumps({teacher: first}))
    save_cells(old, archive.root)
    archived = lambda: json.loads((archive.root / "timings.json").read_text())[teacher]  # noqa: E731
    restore_cells(new, archive.root)  # a fresh root: the archived record comes along, marked as such
    assert json.loads((new.root / "timings.json").read_text())[teacher] == {**first, "restored": True}
    save_cells(new, archive.root)
    assert archived() == first  # a restored record is the archive's own: not a rerun
    again = {"wall_s": 800.0, "finished_at": "2026-12-22 09:00:00"}  # the teacher run again in the new root
    (new.root / "timings.json").write_text(json.dumps({teacher: again}))
    save_cells(new, archive.root)
    save_cells(new, archive.root)  # the same rerun is recorded once
    assert archived() == {**first, "reruns": [again]}
    digested = {**again, "weights_sha256": "a" * 64}  # the runner's start digests it after the fact
    (new.root / "timings.json").write_text(json.dumps({teacher: digested}))
    save_cells(new, archive.root)
    assert archived() == {**first, "reruns": [digested]}
    assert "other weights" not in capsys.readouterr().err  # nothing to compare with yet
    same = {"wall_s": 700.0, "finished_at": "2026-12-23 09:00:00", "weights_sha256": "a" * 64}
    (new.root / "timings.json").write_text(json.dumps({teacher: same}))
    save_cells(new, archive.root)
    assert "other weights" not in capsys.readouterr().err  # the same digest: the same weights
    other = {"wall_s": 600.0, "finished_at": "2026-12-24 09:00:00", "weights_sha256": "b" * 64}
    (new.root / "timings.json").write_text(json.dumps({teacher: other}))
    save_cells(new, archive.root)
    err = capsys.readouterr().err  # compared with the runs that have digests, not only the first
    assert f"{teacher} run at 2026-12-24 09:00:00 made other weights than its run at 2026-12-22" in err
    assert archived() == {**first, "reruns": [digested, same, other]}


def test_runner_records_the_weights_digest_of_finished_jobs(tmp_path):
    from robot_dift.grid.runner import GridRunner, weights_sha256

    plan = GridPlan(load_spec("cpu-table1"), tmp_path)
    teacher = plan.jobs[next(n for n in plan.jobs if n.startswith("standins/teacher"))]
    train = next(j for j in plan.jobs.values() if j.kind == "train")
    assert teacher.weights(tmp_path) == teacher.out(tmp_path)
    assert train.weights(tmp_path).parent == train.out(tmp_path)
    assert next(j for j in plan.jobs.values() if j.kind == "eval").weights(tmp_path) is None
    folder = teacher.out(tmp_path)
    (folder / "unet").mkdir(parents=True)
    (folder / "unet" / "model.safetensors").write_bytes(b"weights")
    (folder / "teacher_report.json").write_text("{}")
    digest = weights_sha256(folder)
    (folder / "teacher_report.json").write_text('{"another": "report"}')  # not weights: same digest
    assert weights_sha256(folder) == digest
    (folder / "unet" / "model.safetensors").write_bytes(b"weightz")
    assert weights_sha256(folder) != digest
    (tmp_path / "timings.json").write_text(json.dumps({teacher.name: {"wall_s": 1.0}}))
    GridRunner(plan)._backfill_digests({teacher.name})  # a record from before digests gets one
    recorded = json.loads((tmp_path / "timings.json").read_text())[teacher.name]
    assert recorded == {"wall_s": 1.0, "weights_sha256": weights_sha256(folder)}
    (tmp_path / "timings.json").write_text(json.dumps({teacher.name: {"wall_s": 1.0, "restored": True}}))
    GridRunner(plan)._backfill_digests({teacher.name})  # another root's run: these weights are not its
    assert "weights_sha256" not in json.loads((tmp_path / "timings.json").read_text())[teacher.name]
    latent = next(j for j in GridPlan(load_spec("cpu-table2"), tmp_path).jobs.values() if j.kind == "latent")
    assert latent.weights(tmp_path) == latent.out(tmp_path) / "latent_encoder"  # not its checkpoints


def test_grid_cli_restores_from_an_archive_and_reports(tmp_path, capsys):
    from robot_dift.cli import main
    from robot_dift.grid.archive import save_cells

    spec = load_spec(OLD_TABLE1)
    old = GridPlan(spec, tmp_path / "old")
    cells = _arm_cells(old, "dino", 0)
    for job in cells:
        _fake_cell(old.root, job, 25)
    save_cells(old, tmp_path / "archive")
    args = [
        "grid",
        "--spec",
        str(OLD_TABLE1),
        "--out",
        str(tmp_path / "new"),
        "--archive",
        str(tmp_path / "archive"),
    ]
    assert main([*args, "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "3 cell(s) would be restored" in out and "60 to run" in out  # 63 cells less the archived 3
    assert not (tmp_path / "new").exists()  # a dry run writes nothing
    assert main([*args, "--report"]) == 0
    assert "restored 3 cell(s)" in capsys.readouterr().out
    result = json.loads((tmp_path / "new" / "reports" / "cpu-table1" / "results.json").read_text())
    assert {(c["arm"], c["successes"]) for c in result["cells"]} == {("dino", 25)}
    # --report-to: the report goes to DIR/<spec>/, and the root's own report (a running grid's) is untouched
    runner_report = tmp_path / "new" / "reports" / "cpu-table1" / "results.md"
    runner_report.write_text("the runner's")
    capsys.readouterr()
    assert main([*args, "--report", "--report-to", str(tmp_path / "snap")]) == 0
    assert runner_report.read_text() == "the runner's"
    printed = capsys.readouterr().out
    assert "# Grid cpu-table1" in printed and "the runner's" not in printed  # the report it wrote
    snap = json.loads((tmp_path / "snap" / "cpu-table1" / "results.json").read_text())
    assert snap["cells"] == result["cells"]
    assert {p.name for p in (tmp_path / "snap" / "cpu-table1").iterdir()} == {
        "results.json",
        "results.md",
        "forest.png",
    }
    capsys.readouterr()
    assert main([*args, "--report-to", str(tmp_path / "other")]) == 2  # a run, not a report: refused
    err = capsys.readouterr().err
    assert "--report-to" in err and "only with --report" in err
    assert not (tmp_path / "other").exists()


def test_time_left_follows_this_runs_pace():
    from robot_dift.grid.plan import Job
    from robot_dift.grid.runner import pace_key, remaining_s

    stage2 = {"stage": "stage2", "encoder": "dinov2", "export": "policy"}
    jobs = [Job("t", "train", stage2, estimate_s=100.0), Job("e", "eval", {}, estimate_s=50.0, lanes=2)]
    assert remaining_s(jobs, {}, lanes=2) == (100 + 2 * 50) / 2  # nothing finished yet: the plan's estimate
    pace = {
        pace_key(jobs[0]): [(200.0, 100.0)]
    }  # Stage II at half its estimate; eval unseen: the overall pace
    assert remaining_s(jobs, pace, lanes=2) == (50 + 2 * 25) / 2
    pace["eval"] = [(10.0, 30.0), (30.0, 90.0)]  # eval jobs take three times theirs
    assert remaining_s(jobs, pace, lanes=1) == 50 + 2 * 150
    stage1 = Job(
        "s", "train", {"stage": "stage1", "encoder": "robot-dift", "export": "backbone"}, estimate_s=10.0
    )
    pace[pace_key(stage1)] = [(100.0, 400.0)]  # a Stage I's pace does not carry over to Stage II jobs
    assert remaining_s(jobs, pace, lanes=1) == 50 + 2 * 150
    assert remaining_s([stage1], pace, lanes=1) == 40
    keys = {
        pace_key(Job("x", "train", {**stage2, "encoder": e}, estimate_s=1.0))
        for e in ("dinov2", "resnet18-gn")
    }
    assert len(keys) == 2  # an encoder trained in Stage II is paced apart from a frozen one


def test_a_resumed_job_is_not_counted_in_the_pace(tmp_path, monkeypatch, capsys):
    """A job resumed from its episodes or checkpoints runs only its rest: its wall time would make the
    run's pace (and the time left) look several times faster than it is."""
    import robot_dift.grid.runner as R
    from robot_dift.grid.plan import Job

    plan = GridPlan(load_spec("cpu-table1"), tmp_path)
    jobs = list(plan.jobs.values())
    kind = lambda k: [j for j in jobs if j.kind == k]  # noqa: E731
    cell, fresh_cell = kind("eval")[:2]
    train, teacher, demos = kind("train")[0], kind("teacher")[0], kind("demos")[0]
    assert not any(R.has_partial_work(j, tmp_path) for j in jobs)
    fresh_cell.out(tmp_path).mkdir(parents=True)  # a folder alone: a job stopped before its first episode
    (fresh_cell.out(tmp_path) / "episodes.jsonl").touch()
    cell.out(tmp_path).mkdir(parents=True)
    (cell.out(tmp_path) / "episodes.jsonl").write_text('{"episode": 0}\n')  # a stopped run's episode
    state = Path("checkpoints") / "step_10" / "train_state.json"
    for folder in (train.out(tmp_path), Path(f"{teacher.out(tmp_path)}.partial") / "vae"):
        (folder / state).parent.mkdir(parents=True)
        (folder / state).write_text("{}")
    (Path(f"{teacher.out(tmp_path)}.partial") / "frames.npz").touch()  # not a checkpoint: no difference
    Path(demos.params["out"] + ".partial").mkdir(parents=True)  # no shard yet: nothing to resume
    resumed = {cell.name, train.name, teacher.name}
    assert {j.name for j in jobs if R.has_partial_work(j, tmp_path)} == resumed

    finished: set[str] = set()
    monkeypatch.setattr(Job, "done", lambda self, root: self.name in finished)

    class Finished:  # a job process that has already exited 0
        def __init__(self, log):
            self._log = (open(log, "w"), log)

        def poll(self):
            return 0

    def launch(runner, job):
        job.out(tmp_path).mkdir(parents=True, exist_ok=True)  # as a real job does first
        finished.add(job.name)
        return Finished(tmp_path / "job.log")

    paced: list[int] = []  # how many finished jobs' wall times each time-left estimate used
    remaining_s = R.remaining_s
    monkeypatch.setattr(
        R,
        "remaining_s",
        lambda js, pace, lanes: paced.append(sum(map(len, pace.values()))) or remaining_s(js, pace, lanes),
    )
    monkeypatch.setattr(R.GridRunner, "_launch", launch)
    status = R.GridRunner(plan, lanes=2, poll_s=0.0).run()
    assert status["done"] == len(jobs) and not status["failed"]
    assert len(paced) == len(jobs) and paced[-1] == len(jobs) - len(resumed)
    lines = [ln for ln in capsys.readouterr().out.splitlines() if " done " in ln]
    marked = {ln.split(" done ")[1].split()[0] for ln in lines if "resumed; not counted in the pace" in ln}
    assert marked == resumed


def test_report_gives_each_seeds_average_and_difference(tmp_path):
    from robot_dift.grid.report import _signed, collect, markdown

    spec = load_spec(OLD_TABLE1)
    plan = GridPlan(spec, tmp_path)
    assert spec.eval.episodes == 50
    # successes per (arm, seed) for button-press-topdown, coffee-button (contact) and faucet-open (lever)
    made = {
        ("robot-dift", 0): (10, 20, 30),
        ("robot-dift", 1): (20, 30, 40),
        ("dino", 0): (15, 20, 40),
        ("dino", 1): (10, 35, 30),
        ("dino", 2): (40, 40, 40),
        ("robot-dift", 2): (50, None, None),  # a seed with cells still missing: not pooled
        ("resnet18-gn", 0): (25, 25, None),  # no seed complete yet
    }
    order = ["button-press-topdown-v3", "coffee-button-v3", "faucet-open-v3"]
    for (arm, seed), ks in made.items():
        for job in _arm_cells(plan, arm, seed):
            k = ks[order.index(job.params["task"])]
            if k is not None:
                _fake_cell(tmp_path, job, k)
    result = collect(plan, resamples=200)
    ref, dino = result["arms"]["robot-dift"], result["arms"]["dino"]
    assert ref["seed_averages"] == pytest.approx({"0": 60 / 150, "1": 90 / 150})
    assert ref["seed_average_std"] == pytest.approx(np.std([0.4, 0.6], ddof=1))
    assert dino["seed_averages"] == pytest.approx({"0": 0.5, "1": 0.5, "2": 0.8})
    average, contact = dino["vs_reference"]["average"], dino["vs_reference"]["contact_sensitive_average"]
    assert average["per_seed"] == pytest.approx({"0": 0.1, "1": -0.1})  # only seeds both arms have
    assert average["per_seed_std"] == pytest.approx(np.std([0.1, -0.1], ddof=1))
    assert average["diff"] == pytest.approx(0.0, abs=1e-12)  # the mean of the per-seed differences
    assert contact["per_seed"] == pytest.approx({"0": 0.05, "1": -0.05})  # the two button tasks only
    assert result["arms"]["resnet18-gn"]["seed_averages"] == {}  # an incomplete seed has no average
    assert result["arms"]["resnet18-gn"]["seed_average_std"] is None
    assert result["arms"]["resnet18-gn"]["average"] is None
    rows = {(r["arm"], r["task"]): r for r in result["arm_task"]}
    assert (rows[("robot-dift", order[0])]["successes"], rows[("robot-dift", order[0])]["seeds"]) == (30, 2)
    assert ref["average"] == pytest.approx(np.mean([30 / 100, 50 / 100, 70 / 100]))  # seeds 0 and 1 only
    assert rows[("resnet18-gn", order[0])]["successes"] == 25  # before any seed is complete: its cells
    assert ("resnet18-gn", order[2]) not in rows
    text = markdown(result)
    assert "## Per training seed" in text
    assert "| dino | 0.50 (+0.10) | 0.50 (-0.10) | 0.80 | 0.17 | 0.14 |" in text
    assert "| robot-dift | 0.40 | 0.60 | - | 0.14 | - |" in text
    assert "| resnet18-gn | - | - | - | - | - |" in text
    assert _signed(-1e-17) == "+0.00" and _signed(-0.051) == "-0.05"


def test_the_cpu_specs_share_one_regime_and_cpu_table1_holds_cpu_calibrate(tmp_path):
    """The CPU specs are one regime (tasks, data, stand-ins, budgets, layouts, seeds), so one root builds
    their common jobs once; cpu-table1 has every cpu-calibrate arm as the same jobs (its reference arms)."""
    specs = {n: load_spec(n) for n in ("cpu-table1", "cpu-table2", "cpu-calibrate", "cpu-vla")}
    t1 = specs["cpu-table1"]
    assert t1.target_tasks == ("button-press-topdown-v3", "button-press-v3", "faucet-open-v3")
    assert t1.budgets.stage2_steps == 2667 and len(t1.seeds) == 5
    assert (t1.standins.teacher_vae_steps, t1.standins.teacher_unet_steps, t1.standins.dino_steps) == (
        1600,
        1000,
        3000,
    )
    for name, spec in specs.items():
        same = (spec.tasks, spec.data, spec.standins, spec.eval, spec.seeds)
        assert same == (t1.tasks, t1.data, t1.standins, t1.eval, t1.seeds), name
        budgets = {k: v for k, v in vars(spec.budgets).items() if not k.startswith("vla_")}  # VLA arms' own
        assert budgets == {k: v for k, v in vars(t1.budgets).items() if not k.startswith("vla_")}, name
        assert {"blind", "oracle-state"} <= {a.name for a in spec.arms}, name  # a floor and a ceiling
    table1, calibrate = GridPlan(t1, tmp_path), GridPlan(specs["cpu-calibrate"], tmp_path)
    assert {a.name for a in specs["cpu-calibrate"].arms} <= {a.name for a in t1.arms}
    assert set(calibrate.jobs) <= set(table1.jobs)


def test_dry_run_estimates_grow_with_the_image_side_as_measured(tmp_path):
    """`--dry-run`'s costs were measured at 64 px; at 96 px the convolutional jobs (the teacher stand-in, an
    encoder trained in Stage II) grow by 1.5 ** 1.7, a Stage II step on cached maps not at all, an
    evaluation episode by 1.5 ** 0.25: the exponents fitted to the same jobs at both sizes."""
    spec = load_spec("cpu-calibrate")

    def at(side):
        return GridPlan(dataclasses.replace(spec, data=dataclasses.replace(spec.data, image_size=side)), tmp_path)

    small, big = at(64), at(96)

    def est(plan, prefix, suffix=""):
        (job,) = [j for n, j in plan.jobs.items() if n.startswith(prefix) and n.endswith(suffix)]
        return job.estimate_s

    setup = _EST_STANDIN_SETUP_S  # a stand-in's frames, evaluation and export: not a per-step cost
    teacher = est(small, "standins/teacher"), est(big, "standins/teacher")
    assert teacher[1] - setup == pytest.approx((teacher[0] - setup) * 1.5**1.7)
    resnet = [est(p, "train/resnet18-gn", "/seed1") for p in (small, big)]
    assert resnet[1] == pytest.approx(resnet[0] * 1.5**1.7)
    # seed 1: the first seed's estimate also holds the frozen encoder's shared cache build
    assert est(big, "train/frozen-random", "/seed1") == est(small, "train/frozen-random", "/seed1")
    e = [est(p, "eval/blind", f"/seed1/{spec.target_tasks[0]}") for p in (small, big)]
    assert e[1] == pytest.approx(e[0] * 1.5**0.25)
