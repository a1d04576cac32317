"""The cpu-vla grid spec: its VLA arms plan VLA training jobs that share cpu-table1's demonstrations,
stand-ins and Stage I, and evaluate like any other arm; bad VLA arms get one line."""

import pytest

from robot_dift.grid.plan import GridPlan
from robot_dift.grid.spec import SPECS_DIR, SpecError, load_spec


def test_cpu_vla_plans_vla_jobs_on_cpu_table1s_demonstrations_and_stage1(tmp_path):
    spec = load_spec("cpu-vla")
    assert {a.name: a.training for a in spec.arms} == {
        "robot-dift": "stage2",
        "vla-dinosiglip": "vla",
        "dift-vla": "vla",
        "blind": "stage2",  # the floor and the ceiling beside the comparison, cpu-table1's own jobs
        "oracle-state": "stage2",
    }
    assert len(spec.seeds) >= 3
    t1 = load_spec("cpu-table1")
    assert spec.target_tasks == t1.target_tasks and spec.data == t1.data
    vla, table1 = GridPlan(spec, tmp_path), GridPlan(t1, tmp_path)
    jobs = [j for j in vla.jobs.values() if j.kind == "vla"]
    assert len(jobs) == 2 * len(spec.seeds)
    dift = next(j for j in jobs if j.name.startswith("train/dift-vla-") and j.name.endswith("seed0"))
    stage1 = next(d for d in dift.deps if d.startswith("stage1/"))
    assert dift.params["towers"] == [f"robot-dift@{tmp_path / stage1 / 'backbone_ema'}"]  # its S2-FPN map
    ds = next(j for j in jobs if j.name.startswith("train/vla-dinosiglip-") and j.name.endswith("seed0"))
    assert ds.params["towers"][1:] == ["siglip:L0"] and ds.params["towers"][0].endswith(":L10")
    assert any(d.startswith("standins/dino-") for d in ds.deps)
    shared = set(vla.jobs) & set(table1.jobs)
    assert stage1 in shared and any(n.startswith("demos/target-") for n in shared)
    dp = {n for n in vla.jobs if n.startswith("train/robot-dift-")}  # DP+rep. is cpu-table1's Robot-DIFT arm
    assert len(dp) == len(spec.seeds) and dp <= shared
    assert {n for n in vla.jobs if n.startswith("eval/robot-dift-")} <= shared
    assert {n for n in vla.jobs if n.startswith(("eval/blind-", "eval/oracle-state-"))} <= shared
    evals = [j for j in vla.jobs.values() if j.kind == "eval" and j.deps == (dift.name,)]
    assert len(evals) == len(spec.target_tasks) and evals[0].params["policy"] == str(
        tmp_path / dift.name / "policy"
    )


def test_tower_parts_are_only_for_vla_arms(tmp_path):
    text = tmp_path / "s.toml"
    base = (SPECS_DIR / "cpu-vla.toml").read_text()
    text.write_text(base.replace('name = "robot-dift"', 'name = "robot-dift"\ntower = ["siglip:L0"]'))
    with pytest.raises(SpecError, match='tower parts are for training = "vla"'):
        load_spec(text)
