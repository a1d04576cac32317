"""Finding the `results.json` another command wrote: an eval folder, a grid report, or the file itself.

results_json("runs/eval/robot_dift")            # an eval folder -> its results.json
results_json("runs/grid/reports/cpu-table1")    # a grid spec's report folder
results_json("runs/grid")                       # a grid root: its one spec's report (several: an error
                                                # that names them, pick one)
"""

from __future__ import annotations

from pathlib import Path


def results_json(path: str | Path, what: str = "an eval folder or a comparison grid") -> Path:
    """The results.json at `path` (a file, a folder holding one, or a grid root with reports/<spec>/)."""
    path = Path(path)
    if path.is_file():
        return path
    if (path / "results.json").is_file():
        return path / "results.json"
    reports = sorted(p.parent for p in (path / "reports").glob("*/results.json")) if path.is_dir() else []
    if len(reports) == 1:
        return reports[0] / "results.json"
    if reports:
        raise FileNotFoundError(
            f"{path}: a grid root with several specs' reports; pass one of: {', '.join(map(str, reports))}"
        )
    raise FileNotFoundError(f"{path}: no results.json ({what})")
