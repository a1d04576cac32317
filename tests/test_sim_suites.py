"""Suites mirror the paper's RoboCasa-24 table; names are validated with suggestions."""

import pytest

from robot_dift.sim.instructions import METAWORLD_TASKS
from robot_dift.sim.suites import (
    CATEGORIES,
    SUITES,
    check_task,
    get_suite,
    resolve_tasks,
    task_category,
)


def test_mw24_mirrors_robocasa24_category_by_category():
    mw, rc = get_suite("mw-24"), get_suite("robocasa-24")
    assert len(mw.tasks) == len(rc.tasks) == 24
    assert tuple(mw.categories) == tuple(rc.categories) == CATEGORIES
    assert [len(g) for g in mw.categories.values()] == [8, 4, 2, 2, 3, 3, 2]
    assert [len(g) for g in mw.categories.values()] == [len(g) for g in rc.categories.values()]
    assert all(t in METAWORLD_TASKS for t in mw.tasks)
    assert set(get_suite("mw-24-contact").tasks) == set(mw.contact_sensitive_tasks)
    assert len(mw.contact_sensitive_tasks) == 5


def test_every_suite_resolves_and_mw50_is_complete():
    for name in SUITES:
        assert resolve_tasks(suite=name) == list(get_suite(name).tasks)
    assert sorted(get_suite("mw-50").tasks) == sorted(METAWORLD_TASKS)
    assert len(get_suite("libero-10").tasks) == 10


def test_unknown_names_fail_with_suggestions_and_the_valid_list():
    with pytest.raises(ValueError, match=r"unknown suite 'mw24'\. Did you mean 'mw-24'.*Valid: .*mw-cpu"):
        get_suite("mw24")
    with pytest.raises(ValueError, match=r"Did you mean 'peg-insert-side-v3'.*Valid: assembly-v3"):
        check_task("peg-insert-sde-v3")
    with pytest.raises(ValueError, match="malformed robocasa task"):
        check_task("robocasa/")
    with pytest.raises(ValueError, match="exactly one"):
        resolve_tasks(suite="mw-24", tasks="reach-v3")
    with pytest.raises(ValueError, match="repeats"):
        resolve_tasks(tasks="reach-v3,reach-v3")


def test_task_list_parsing_and_categories():
    assert resolve_tasks(tasks=" drawer-open-v3, assembly-v3 ") == ["drawer-open-v3", "assembly-v3"]
    assert task_category("assembly-v3") == "insertion"
    assert task_category("robocasa/CoffeePressButton") == "buttons"
    assert task_category("reach-v3") == "other"
