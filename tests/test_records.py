"""Finding results.json: a file, a folder, a grid root with one or several specs' reports."""

import pytest

from robot_dift.records import results_json


def test_results_json_resolves_files_folders_and_grid_roots(tmp_path):
    eval_dir = tmp_path / "eval"
    eval_dir.mkdir()
    (eval_dir / "results.json").write_text("{}")
    assert results_json(eval_dir) == eval_dir / "results.json"
    assert results_json(eval_dir / "results.json") == eval_dir / "results.json"
    root = tmp_path / "grid"
    (root / "reports" / "cpu-table1").mkdir(parents=True)
    (root / "reports" / "cpu-table1" / "results.json").write_text("{}")
    assert results_json(root) == root / "reports" / "cpu-table1" / "results.json"  # its one spec
    (root / "reports" / "cpu-table2").mkdir()
    (root / "reports" / "cpu-table2" / "results.json").write_text("{}")
    with pytest.raises(
        FileNotFoundError, match="several specs' reports; pass one of: .*cpu-table1.*cpu-table2"
    ):
        results_json(root)
    with pytest.raises(FileNotFoundError, match=r"no results.json \(a comparison grid\)"):
        results_json(tmp_path / "missing", "a comparison grid")
