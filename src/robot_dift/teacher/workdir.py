"""The run folder of a pretraining command: `<out>.partial/`, its manifest, and the time budget.

A pretraining command (`pretrain-teacher`, `pretrain-encoder`) keeps everything it needs to resume
in `<out>.partial/`: `manifest.json` (what decides the result: the content fields of the config,
dataset fingerprints, architectures), the frame set, and one step-runner folder per training phase
(checkpoints + metrics.jsonl). Re-running the same command continues from there; a manifest that
differs is refused, naming what differs. The finished folder is written atomically to `<out>`.
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import os
import shutil
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from robot_dift.data.base import file_fingerprint
from robot_dift.io_utils import write_json_atomic

MANIFEST_FILE = "manifest.json"


def check_overrides(config_class: type, overrides: dict[str, Any], function: str) -> None:
    """Raise TypeError for a keyword that is not a field of `config_class` (with a did-you-mean)."""
    names = {f.name for f in dataclasses.fields(config_class)}
    for key in overrides:
        if key not in names:
            hint = difflib.get_close_matches(key, names, n=1)
            raise TypeError(
                f"{function}() got an unknown option {key!r}{f' (did you mean {hint[0]!r}?)' if hint else ''}; "
                f"options are the {config_class.__name__} fields: {', '.join(sorted(names))}"
            )


def check_datasets(datasets: Sequence[str | os.PathLike]) -> list[Path]:
    if isinstance(datasets, str | os.PathLike):
        raise TypeError(f"datasets must be a list of paths, got the single path {str(datasets)!r}")
    paths = [Path(p) for p in datasets]
    if not paths:
        raise ValueError("no datasets given: pass at least one robomimic HDF5 file or LeRobot v3.0 directory")
    for p in paths:
        if not p.exists():
            raise FileNotFoundError(f"dataset not found: {p}")
    return paths


def work_dir_of(out_dir: Path) -> Path:
    return out_dir.with_name(out_dir.name + ".partial")


def check_out_dir(out_dir: Path, resume: bool, overwrite: bool, what: str, is_ours: bool) -> None:
    """An existing `out_dir` is replaced only with `overwrite`, or when its run is being resumed."""
    if out_dir.exists() and not out_dir.is_dir():
        raise FileExistsError(f"{out_dir} exists and is not a directory")
    if out_dir.exists() and not overwrite and not (resume and work_dir_of(out_dir).is_dir()):
        kind = f"a {what}" if is_ours else f"not a {what} folder"
        raise FileExistsError(
            f"{out_dir} already exists ({kind}); pass overwrite=True (--overwrite) to replace it"
        )


def dataset_fingerprint(path: str | os.PathLike) -> str:
    """Changes whenever the dataset's content does (LeRobot: its meta files; HDF5: the file)."""

    path = Path(path)
    if path.is_dir():
        return ";".join(file_fingerprint(f) for f in sorted(path.glob("meta/**/*")) if f.is_file())
    return file_fingerprint(path)


def prepare_work_dir(work: Path, manifest: dict[str, Any], resume: bool) -> None:
    """Keep `work` for a resume with the same manifest (refuse a different one); else start it afresh."""
    manifest = json.loads(json.dumps(manifest))  # tuples -> lists, as read back from disk
    if work.exists() and resume:
        path = work / MANIFEST_FILE
        old = json.loads(path.read_text()) if path.is_file() else None
        if old != manifest:
            diff = sorted(k for k in set(manifest) | set(old or {}) if (old or {}).get(k) != manifest.get(k))
            raise ValueError(
                f"{work} holds checkpoints of a different run (differs in: {', '.join(diff) or 'manifest missing'}); "
                "re-run with the original data/size/seed, or with resume=False (--no-resume) to start over"
            )
        return
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    write_json_atomic(work / MANIFEST_FILE, manifest)


@dataclasses.dataclass
class TimeBudget:
    """A wall-clock budget for a whole command (None: unlimited), measured from `start`."""

    budget_s: float | None
    start: float = dataclasses.field(default_factory=time.monotonic)

    def deadline(self, reserve_s: float = 0.0) -> float | None:
        return None if self.budget_s is None else self.start + self.budget_s - reserve_s

    @staticmethod
    def left(deadline: float | None) -> float | None:
        """Seconds until `deadline` (>= 0), or None for no deadline: a phase's runner budget."""
        return None if deadline is None else max(0.0, deadline - time.monotonic())
