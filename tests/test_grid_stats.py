"""The grid's seed-level statistics (grid/stats.py) against hand-computed cases, and the report's fields."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from helpers import COMMITTED_RUN as RUN
from helpers import COMMITTED_RUN_SPECS as OLD_SPEC
from helpers import REPO

from robot_dift.grid.plan import GridPlan
from robot_dift.grid.spec import SpecError, load_spec, parse_spec
from robot_dift.grid.stats import (
    hierarchical_bootstrap,
    holm,
    min_detectable_difference,
    paired_bootstrap,
    seed_t_interval,
)

ARCHIVE = REPO / "docs/measured/grid/cells"


def test_seed_t_interval_three_seeds_by_hand():
    # d = (0.1, 0.2, 0.3): mean 0.2, sd 0.1 (ddof 1), se = 0.1 / sqrt(3) = 0.0577350;
    # t_{0.975, 2} = 4.3026527 (scipy.stats.t.ppf(0.975, 2)), half width 4.3026527 * 0.0577350 = 0.2484138
    # t = 0.2 / 0.0577350 = 3.4641016; with 2 df the t cdf is 1/2 + t / (2 sqrt(t^2 + 2)), so the two-sided
    # p = 1 - t / sqrt(t^2 + 2) = 1 - 3.4641016 / sqrt(14) = 0.0741799
    got = seed_t_interval([0.1, 0.2, 0.3])
    assert got["diff"] == pytest.approx(0.2)
    assert got["ci"] == pytest.approx([0.2 - 0.2484138, 0.2 + 0.2484138], abs=1e-6)
    assert (got["df"], got["level"]) == (2, 0.95)
    assert got["t"] == pytest.approx(3.4641016, abs=1e-6)
    assert got["p"] == pytest.approx(1 - 3.4641016 / math.sqrt(14), abs=1e-6)
    # with 2 df the quantile is closed-form: the two-sided level q has t = q sqrt(2 / (1 - q^2))
    # (q = 0.95: 4.3026527, as above); at Holm's first level for m = 6, q = 1 - 0.05 / 6: t = 10.8858666
    wide = seed_t_interval([0.1, 0.2, 0.3], level=1 - 0.05 / 6)
    assert wide["ci"][1] - 0.2 == pytest.approx(10.8858666 * 0.0577350, abs=1e-6)


def test_seed_t_interval_reproduces_the_dino_stand_ins_outside_recomputation():
    # issue 30: the DINO stand-in's per-seed differences from Robot-DIFT in the 2026-12-21 run (0.14, 0.12,
    # 0.0133) give a 2-df t interval of [-0.08, +0.26]: mean 0.0911, sd 0.0681, se 0.0393, 4.3027 * 0.0393
    got = seed_t_interval([0.14, 0.12, 0.2 / 15])
    assert [round(x, 2) for x in got["ci"]] == [-0.08, 0.26]
    assert got["p"] > 0.05  # uncorrected, it already contains 0


def test_seed_t_interval_edge_cases():
    same = seed_t_interval([0.1, 0.1, 0.1])  # no spread: a point interval, and a sure difference
    assert same["ci"] == pytest.approx([0.1, 0.1]) and same["p"] == 0.0
    assert seed_t_interval([0.0, 0.0])["p"] == 1.0
    with pytest.raises(ValueError, match=">= 2 per-seed differences"):
        seed_t_interval([0.3])
    with pytest.raises(ValueError, match="level=1.5"):
        seed_t_interval([0.1, 0.2], level=1.5)


def test_holm_by_hand():
    # p = (0.01, 0.04, 0.03), m = 3: sorted 0.01, 0.03, 0.04 -> 3 * 0.01 = 0.03, 2 * 0.03 = 0.06,
    # max(0.06, 1 * 0.04) = 0.06; at 0.05 only the first is rejected (Bonferroni would reject it too;
    # plain 0.05 would reject all three)
    got = holm({"a": 0.01, "b": 0.04, "c": 0.03})
    assert {k: v["rank"] for k, v in got.items()} == {"a": 1, "c": 2, "b": 3}
    assert {k: v["p_adjusted"] for k, v in got.items()} == pytest.approx({"a": 0.03, "c": 0.06, "b": 0.06})
    assert {k: v["rejected"] for k, v in got.items()} == {"a": True, "c": False, "b": False}
    assert {k: v["level"] for k, v in got.items()} == pytest.approx(
        {"a": 1 - 0.05 / 3, "c": 1 - 0.05 / 2, "b": 0.95}
    )
    # step-down: (0.001, 0.02) with m = 2 -> 0.002, 0.02: both rejected (Bonferroni: 0.04 also < 0.05)
    assert all(v["rejected"] for v in holm({"x": 0.001, "y": 0.02}).values())
    # a comparison without data counts in m and is never rejected
    part = holm({"x": 0.02, "y": None}, m=2)
    assert part["x"]["p_adjusted"] == pytest.approx(0.04) and part["y"]["rejected"] is False
    with pytest.raises(ValueError, match="m=1"):
        holm({"x": 0.1, "y": 0.2}, m=1)


def test_min_detectable_difference_has_the_power_it_claims():
    rng = np.random.default_rng(0)
    from scipy import stats

    for seeds, alpha in ((3, 0.05), (5, 0.05 / 6)):
        sd = 0.05
        mdd = min_detectable_difference(sd, seeds, alpha=alpha)
        # Monte Carlo: the paired t test over `seeds` normal differences of mean mdd rejects 80% of the time
        d = rng.normal(mdd, sd, size=(200_000, seeds))
        t = d.mean(1) / (d.std(1, ddof=1) / math.sqrt(seeds))
        power = np.mean(np.abs(t) > stats.t.ppf(1 - alpha / 2, seeds - 1))
        assert power == pytest.approx(0.8, abs=0.005)
    # many seeds: the normal formula (z_{0.975} + z_{0.8}) sd / sqrt(S) = 2.8016 sd / sqrt(S)
    assert min_detectable_difference(1.0, 2000) * math.sqrt(2000) == pytest.approx(2.8016, abs=0.01)
    # 3 seeds at alpha = 0.05: close to the textbook (t_{0.975,2} + t_{0.8,2}) sd / sqrt(3) = 5.364 sd / sqrt(3)
    assert min_detectable_difference(1.0, 3) * math.sqrt(3) == pytest.approx(5.364, rel=0.1)
    assert min_detectable_difference(0.0, 3) == 0.0
    with pytest.raises(ValueError, match="seeds=1"):
        min_detectable_difference(0.1, 1)


def test_hierarchical_bootstrap_by_hand():
    # constant within each seed: per-seed differences (0, 0, 1); the resampled mean is k/3 with
    # P(k=0) = (2/3)^3 = 0.30 and P(k=3) = (1/3)^3 = 0.037, both above 2.5%: the interval is [0, 1]
    a = np.array([[0.0] * 4, [0.0] * 4, [1.0] * 4])
    got = hierarchical_bootstrap(a, np.zeros_like(a), resamples=4000)
    assert got["diff"] == pytest.approx(1 / 3) and got["ci"] == [0.0, 1.0] and not got["excludes_zero"]
    # within task: task A all successes, task B all failures on every seed: a stratified resample keeps
    # each task's share, so every draw is 0.5 exactly; unstratified, it is not
    a = np.array([[1, 1, 0, 0]] * 3, dtype=float)
    strata = np.array(["A", "A", "B", "B"])
    assert hierarchical_bootstrap(a, np.zeros_like(a), resamples=500, strata=strata)["ci"] == [0.5, 0.5]
    assert hierarchical_bootstrap(a, np.zeros_like(a), resamples=500)["ci"] != [0.5, 0.5]
    with pytest.raises(ValueError, match="one shape"):
        hierarchical_bootstrap(a, np.zeros((2, 4)))


def test_hierarchical_bootstrap_draws_layouts_per_seed_and_crossed_does_not():
    # two identical seeds, 20 layouts, half successes: the crossed bootstrap draws one set of layouts for
    # both seeds, so its mean is one share of 20 draws (sd sqrt(0.25 / 20) = 0.112); the hierarchical one
    # draws each seed's layouts afresh and averages two independent shares (sd 0.112 / sqrt(2) = 0.079):
    # its interval is sqrt(2) narrower here (where seeds agree, the seeds add no spread)
    a = np.array([[1.0] * 10 + [0.0] * 10] * 2)
    b = np.zeros_like(a)
    crossed = paired_bootstrap(a, b, resamples=20_000)["ci95"]
    hier = hierarchical_bootstrap(a, b, resamples=20_000)["ci"]
    assert (crossed[1] - crossed[0]) / (hier[1] - hier[0]) == pytest.approx(math.sqrt(2), rel=0.15)
    assert crossed[1] - crossed[0] == pytest.approx(2 * 1.96 * math.sqrt(0.25 / 20), rel=0.1)


def _fake_cell(root, job, successes):
    """A finished evaluation as `evaluate` leaves it: records, the settings they were made with, results."""
    out = job.out(root)
    out.mkdir(parents=True, exist_ok=True)
    n, task = job.params["episodes"], job.params["task"]
    lines = [json.dumps({"task": task, "episode": i, "success": i < successes}) for i in range(n)]
    (out / "episodes.jsonl").write_text("\n".join(lines) + "\n")
    (out / "eval_config.json").write_text(
        json.dumps({k: job.params[k] for k in ("seed", "max_steps", "policy_name")})
    )
    (out / "results.json").write_text(json.dumps({"complete": True, "episodes_found": n}))


def _fill(plan, root, made):
    order = list(plan.spec.target_tasks)
    for job in plan.jobs.values():
        if job.kind != "eval":
            continue
        arm, task, seed = job.cells[0]
        if (arm, seed) in made:
            _fake_cell(root, job, made[(arm, seed)][order.index(task)])


def test_report_has_the_seed_level_fields_and_marks_only_what_holm_keeps(tmp_path):
    from robot_dift.grid.report import collect, markdown

    plan = GridPlan(load_spec(OLD_SPEC["cpu-table1"]), tmp_path)  # 50 layouts per task; 6 comparisons
    made = {}
    for seed in (0, 1, 2):
        made[("robot-dift", seed)] = (20, 20, 20)
        made[("dino", seed)] = (45, 45, 45)  # +0.5 on every seed: resolved whatever the correction
        made[("dift-n1", seed)] = (20 + 4 * (seed - 1), 20, 20 + 5 * (seed - 1))  # sign changes: not
        made[("resnet18-gn", seed)] = (24 + seed, 23, 24)  # small, steady gain
        made[("dift-clean", seed)] = (23 + seed,) * 3  # +0.06, +0.08, +0.10: p = 0.020 uncorrected
    _fill(plan, tmp_path, made)
    result = collect(plan, resamples=300)
    st = result["statistics"]
    assert st["headline"] == "seed_t_holm" and st["comparisons"] == 6 and st["spec_seeds"] == 3
    assert st["average"]["marked"] == ["dino", "resnet18-gn"] and st["average"]["mdd80"] > 0
    for name in ("dino", "dift-n1", "resnet18-gn", "dift-clean"):
        d = result["arms"][name]["vs_reference"]["average"]
        for key in ("diff", "per_seed", "seed_t", "holm", "headline", "marked", "mdd80"):
            assert key in d, (name, key)
        assert set(d["hierarchical_bootstrap"]) >= {"ci", "level", "excludes_zero", "resamples"}
        assert set(d["layout_crossed_bootstrap"]) >= {"ci", "level", "excludes_zero", "resamples"}
        assert d["headline"]["ci"][0] <= d["seed_t"]["ci"][0] <= d["diff"] <= d["seed_t"]["ci"][1]
        assert d["headline"]["level"] == pytest.approx(d["holm"]["level"])
    dino = result["arms"]["dino"]["vs_reference"]["average"]
    assert dino["holm"]["rank"] == 1 and dino["marked"]
    resnet = result["arms"]["resnet18-gn"]["vs_reference"]["average"]
    # resnet's per-seed differences ((4 + s + 3 + 4) / 150 = 0.073, 0.080, 0.087) have small spread: uncorrected and corrected
    # t both exclude 0, and Holm (rank 2 of 6, level 1 - 0.05/5) keeps it
    assert resnet["per_seed"] == pytest.approx({"0": 11 / 150, "1": 12 / 150, "2": 13 / 150})
    assert resnet["marked"] and resnet["holm"]["rank"] == 2
    assert result["arms"]["dift-n1"]["vs_reference"]["average"]["marked"] is False
    # dift-clean: sd 0.02, t = 0.08 / (0.02 / sqrt 3) = 6.93, p = 1 - t / sqrt(t^2 + 2) = 0.0202 (2 df):
    # its uncorrected 95% interval excludes 0, but Holm tests it third of 6 at 0.05 / 4 = 0.0125: not marked
    clean = result["arms"]["dift-clean"]["vs_reference"]["average"]
    assert clean["seed_t"]["p"] == pytest.approx(1 - 6.9282 / math.sqrt(6.9282**2 + 2), abs=1e-4)
    assert clean["seed_t"]["ci"][0] > 0 and clean["holm"]["rank"] == 3
    assert clean["holm"]["p_adjusted"] == pytest.approx(4 * clean["seed_t"]["p"])
    assert clean["headline"]["ci"][0] < 0 and not clean["marked"]
    # the arms with no cells: a comparison without data, never marked
    assert result["arms"]["robot-dino"]["vs_reference"] == {
        "seeds": 0,
        "note": "no seed is complete for both arms yet",
    }
    text = markdown(result)
    assert "Holm-corrected over the 6 comparisons" in text and "## Seed-level statistics" in text
    assert "| dino | dinov2 | s2fpn | none | stage2 | 3 | 0.90 | **+0.50 [+0.50, +0.50]** |" in text


def test_one_seed_has_no_headline_and_marks_nothing(tmp_path):
    from robot_dift.grid.report import collect, markdown

    plan = GridPlan(load_spec("cpu-table1"), tmp_path)
    _fill(plan, tmp_path, {("robot-dift", 0): (10, 10, 10), ("dino", 0): (40, 40, 40)})
    result = collect(plan, resamples=200)
    d = result["arms"]["dino"]["vs_reference"]["average"]
    assert d["seed_t"] is None and d["headline"] is None and d["marked"] is False
    assert d["layout_crossed_bootstrap"]["excludes_zero"]  # layout noise alone would have called it
    assert "[n/a: 1 seed]" in markdown(result)


def test_targets_are_checked_and_printed(tmp_path):
    from robot_dift.grid.report import collect, markdown

    spec = load_spec("cpu-table1")
    data = {
        "name": "t",
        "reference": "robot-dift",
        "tasks": {"target": list(spec.target_tasks), "pretrain": list(spec.tasks.pretrain)},
        "arms": [
            {"name": "robot-dift", "encoder": "robot-dift", "stage1": "anneal"},
            {"name": "dino", "encoder": "dinov2"},
            {"name": "resnet18-gn", "encoder": "resnet18-gn", "readout": "native"},
        ],
        "targets": [
            {"name": "big", "arms": ["dino"], "minus": "resnet18-gn", "at_least": 0.3},
            {"name": "any", "arms": ["robot-dift", "dino"], "minus": "resnet18-gn"},
            {"name": "every", "arms": ["robot-dift", "dino"], "minus": "resnet18-gn", "every": True},
        ],
    }
    plan = GridPlan(parse_spec(data), tmp_path)
    made = {}
    for seed in (0, 1, 2):
        made[("resnet18-gn", seed)] = (10, 10, 10)
        made[("robot-dift", seed)] = (10 + seed, 11, 10)  # +0.01 .. +0.02: not resolved
        made[("dino", seed)] = (30 + seed, 31, 30)  # +0.41 .. +0.42: resolved and >= 0.3
    _fill(plan, tmp_path, made)
    result = collect(plan, resamples=200)
    met = {t["name"]: t["met"] for t in result["targets"]}
    assert met == {"big": True, "any": True, "every": False}
    assert result["targets"][0]["family"] == 2  # dino - resnet18-gn and robot-dift - resnet18-gn, once each
    text = markdown(result)
    assert "**big: MET**" in text and "**every: NOT MET**" in text
    assert [t["status"] for t in result["targets"]] == ["met", "met", "not met"]
    # with one seed nothing is decided yet: the targets say so instead of "not met"
    one = GridPlan(parse_spec(data), tmp_path / "one")
    _fill(one, tmp_path / "one", {k: v for k, v in made.items() if k[1] == 0})
    early = collect(one, resamples=200)
    assert [t["status"] for t in early["targets"]] == ["pending"] * 3
    assert "**big: NOT YET DECIDED**" in markdown(early)
    # short of the spec's seeds, an unresolved target is still open, not missed; a resolved one is met
    two = GridPlan(parse_spec(data), tmp_path / "two")
    _fill(two, tmp_path / "two", {k: v for k, v in made.items() if k[1] < 2})
    partial = collect(two, resamples=200)
    assert [t["status"] for t in partial["targets"]][2] == "pending"
    assert "waiting for the spec's 3 paired seeds of robot-dift - resnet18-gn (has 2)" in markdown(partial)
    bad = {**data, "targets": [{"name": "x", "arms": ["dinov3"], "minus": "dino"}]}
    with pytest.raises(SpecError, match="'dinov3' is not an arm"):
        parse_spec(bad)
    bad = {**data, "targets": [{"name": "x", "arms": ["dino"], "minus": "robot-dift", "on": "median"}]}
    with pytest.raises(SpecError, match="on='median'"):
        parse_spec(bad)


@pytest.mark.parametrize("name", ["cpu-table1", "cpu-table2"])
def test_the_committed_run_re_reports_with_the_same_counts(tmp_path, name, archived_cpu):
    """Rebuilt from the committed archive alone, the 2026-12-21 run's counts, rates, per-seed differences
    and layout-crossed intervals are those of its committed report; the seed-level fields are new."""
    from robot_dift.grid.archive import restore_cells
    from robot_dift.grid.report import collect

    plan = GridPlan(load_spec(OLD_SPEC[name]), tmp_path)
    restore_cells(plan, ARCHIVE)
    new = collect(plan, resamples=200)
    committed = json.loads((RUN / name / "results.json").read_text())
    ran = set(committed["arms"])
    assert [c for c in new["cells"] if c["arm"] in ran] == committed["cells"]
    assert [r for r in new["arm_task"] if r["arm"] in ran] == committed["arm_task"]
    # every arm of the committed report is complete (an arm a spec has gained since has no cells yet)
    assert not [m for m in new["missing_cells"] if m["arm"] in committed["arms"]]
    for arm, a in committed["arms"].items():
        b = new["arms"][arm]
        assert (a["average"], a["seed_averages"]) == (b["average"], b["seed_averages"])
        for key in ("average", "contact_sensitive_average"):
            if "vs_reference" not in a:
                continue
            x, y = a["vs_reference"][key], b["vs_reference"][key]
            assert (x["diff"], x["per_seed"]) == (y["diff"], y["per_seed"])
    if name == "cpu-table1":  # issue 30's outside recomputation: the DINO stand-in's seed-level t interval
        dino = new["arms"]["dino"]["vs_reference"]["average"]
        assert [round(v, 2) for v in dino["seed_t"]["ci"]] == [-0.08, 0.26]
        assert new["statistics"]["average"]["marked"] == []  # Holm over 6 takes its +0.09 back
    else:
        assert new["statistics"]["average"]["marked"] == ["direct-finetune"]


@pytest.mark.slow
def test_the_committed_layout_crossed_intervals_are_unchanged(tmp_path, archived_cpu):
    """At the report's 10,000 resamples, the layout-crossed column is the committed report's interval,
    draw for draw (about 25 s)."""
    from robot_dift.grid.archive import restore_cells
    from robot_dift.grid.report import collect

    plan = GridPlan(load_spec(OLD_SPEC["cpu-table1"]), tmp_path)
    restore_cells(plan, ARCHIVE)
    new = collect(plan)
    committed = json.loads((RUN / "cpu-table1" / "results.json").read_text())
    for arm, a in committed["arms"].items():
        for key in ("average", "contact_sensitive_average"):
            if a.get("vs_reference"):  # the reference arm has none
                got = new["arms"][arm]["vs_reference"][key]["layout_crossed_bootstrap"]["ci"]
                assert a["vs_reference"][key]["layout_crossed_bootstrap"]["ci"] == got


def test_cpu_calibrate_shares_cpu_table1s_jobs_and_names_its_targets(tmp_path):
    spec = load_spec("cpu-calibrate")
    assert spec.reference == "blind" and len(spec.seeds) >= 5
    assert {a.encoder for a in spec.arms} >= {
        "blind", "oracle-state", "frozen-random", "robot-dift", "dinov2", "resnet18-gn"
    }  # fmt: skip
    assert {t.name for t in spec.targets} == {"floor-to-ceiling", "trained-above-random", "images-used"}
    ceiling = next(t for t in spec.targets if t.name == "floor-to-ceiling")
    assert ceiling.arms == ("oracle-state",) and ceiling.minus == "blind" and ceiling.at_least == 0.30
    calibrate, table1 = GridPlan(spec, tmp_path), GridPlan(load_spec("cpu-table1"), tmp_path)
    for arm in ("robot-dift", "dino", "resnet18-gn"):  # the same jobs, so cpu-table1's cells restore
        mine = {j.name for j in calibrate.jobs.values() if j.kind == "eval" and j.cells[0][0] == arm}
        theirs = {j.name for j in table1.jobs.values() if j.kind == "eval" and j.cells[0][0] == arm}
        assert theirs and theirs <= mine
