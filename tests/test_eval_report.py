"""Aggregation as in the paper: category means of task rates, task-weighted averages."""

from robot_dift.eval.report import format_table1, results_markdown, summarize


def _records(task, outcomes):
    return [
        {"task": task, "episode": i, "success": ok, "first_success_step": 10 if ok else None, "seconds": 1.0}
        for i, ok in enumerate(outcomes)
    ]


def test_category_means_and_task_weighted_averages():
    records = (
        _records("button-press-v3", [1, 1, 1, 1])  # buttons 1.0
        + _records("coffee-button-v3", [1, 0, 1, 0])  # buttons 0.5
        + _records("assembly-v3", [0, 0, 0, 0])  # insertion 0.0
        + _records("drawer-open-v3", [1, 1, 1, 0])  # drawers 0.75
        + [
            {"task": "drawer-open-v3", "episode": 9, "success": True, "first_success_step": 3, "seconds": 1.0}
        ]  # outside range
    )
    tasks = ["button-press-v3", "coffee-button-v3", "assembly-v3", "drawer-open-v3"]
    r = summarize(records, tasks, episodes=4)
    assert r["categories"] == {"drawers": 0.75, "buttons": 0.75, "insertion": 0.0}  # Table-1 row order
    assert r["average"] == (1.0 + 0.5 + 0.0 + 0.75) / 4
    assert r["contact_sensitive_average"] == (1.0 + 0.5 + 0.0) / 3  # task-weighted, not (0.75 + 0) / 2
    assert r["complete"] and r["episodes_found"] == 16
    assert r["tasks"]["drawer-open-v3"]["episodes"] == 4


def test_incomplete_results_and_table_layout():
    r = summarize(_records("button-press-v3", [1, 0]), ["button-press-v3", "peg-insert-side-v3"], episodes=4)
    assert not r["complete"] and r["tasks"]["peg-insert-side-v3"]["success_rate"] is None
    assert r["average"] == 0.5  # over the tasks that have episodes
    table = format_table1([r, r], ["A", "B"]).splitlines()
    assert table[0] == "| Category | A | B |"
    assert "| Buttons | 0.50 | 0.50 |" in table and "| Insertion | - | - |" in table
    assert "**Incomplete**: 2 of 8 episodes" in results_markdown(r, "A")
