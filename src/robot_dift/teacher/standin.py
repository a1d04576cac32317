"""The skeleton both CPU stand-ins run on: the tiny teacher (`pretrain_teacher`) and the DINO-trained
ViT (`pretrain_encoder`).

    run = StandInRun.start(config, datasets, out_dir, manifest, what="tiny teacher", ...)
    frame_set = run.frames()                    # <out>.partial/frames.npz, timed as "data"
    end = run.deadline()                        # the budget less a final reserve for the export
    with run.phase("train"):                    # each step's wall time, by name
        ...
    with run.export(report, REPORT_FILE) as tmp:   # <out>/ written atomically; the report last
        ...
    return run.finish(done=...)                 # <out>.partial/ removed once the steps are all done

What differs between them - their phases, their report, what the folder holds - stays in their own
module; what a stand-in run is (its checks, its work folder, its frames, its clock, its folder) is here.
"""

from __future__ import annotations

import os
import shutil
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

from robot_dift.io_utils import atomic_dir, write_json_atomic
from robot_dift.teacher.frames import FrameSet, load_or_build_frame_set
from robot_dift.teacher.workdir import (
    TimeBudget,
    check_datasets,
    check_out_dir,
    check_overrides,
    prepare_work_dir,
    work_dir_of,
)

C = TypeVar("C")


def standin_config(config_class: type[C], config: C | None, overrides: dict[str, Any], caller: str) -> C:
    """`config` (default: the class's defaults) with `overrides` (fields of the class, checked by name)."""
    check_overrides(config_class, overrides, caller)
    return (config or config_class()).replace(**overrides)


@dataclass
class StandInRun:
    config: Any  # TeacherConfig | EncoderPretrainConfig
    datasets: list[Path]
    out_dir: Path
    work: Path  # <out>.partial/: checkpoints, frames, anything a resume needs
    budget: TimeBudget
    progress: bool
    wall: dict[str, float] = field(default_factory=dict)

    @classmethod
    def start(
        cls,
        config: Any,
        datasets: Sequence[str | os.PathLike],
        out_dir: str | os.PathLike,
        manifest: Callable[[Any, list[Path]], dict],
        *,
        what: str,
        is_done: Callable[[Path], bool],
        resume: bool,
        overwrite: bool,
        progress: bool,
    ) -> StandInRun:
        """Check the datasets and the output folder, then open (or resume) the work folder, whose
        `manifest(config, datasets)` a resume must match."""
        budget = TimeBudget(config.time_budget_s)
        datasets = check_datasets(datasets)
        out_dir = Path(out_dir)
        check_out_dir(out_dir, resume, overwrite, what, is_done(out_dir))
        work = work_dir_of(out_dir)
        prepare_work_dir(work, manifest(config, datasets), resume)
        return cls(config, datasets, out_dir, work, budget, progress)

    @contextmanager
    def phase(self, name: str) -> Iterator[None]:
        """Time the block as `wall[name]` (seconds)."""
        t = time.monotonic()
        yield
        self.wall[name] = time.monotonic() - t

    def frames(self) -> FrameSet:
        """The datasets' (and random layouts') frames, cached in the work folder."""
        with self.phase("data"):
            return load_or_build_frame_set(
                self.work / "frames.npz", self.datasets, self.config, self.progress
            )

    def deadline(self) -> float | None:
        """When training must end: the budget less a final reserve (max(5 s, 2 %)) for the export."""
        budget_s = self.config.time_budget_s
        return self.budget.deadline(reserve_s=max(5.0, 0.02 * budget_s) if budget_s else 0.0)

    @contextmanager
    def export(self, report: dict, report_file: str) -> Iterator[Path]:
        """The output folder, written atomically: the block fills the temporary folder it is given,
        then the report (with every phase's wall time) goes in last."""
        t = time.monotonic()
        with atomic_dir(self.out_dir) as tmp:
            yield tmp
            self.wall["export"] = time.monotonic() - t
            self.wall["total"] = time.monotonic() - self.budget.start
            report["wall_time_s"] = {k: round(v, 2) for k, v in self.wall.items()}
            write_json_atomic(tmp / report_file, report)

    def finish(self, done: bool) -> Path:
        """Drop the work folder once every phase ran its steps (unless `keep_checkpoints`); a run a
        budget stopped keeps it, so a later run with more time trains on."""
        if done and not self.config.keep_checkpoints:
            shutil.rmtree(self.work, ignore_errors=True)
        return self.out_dir
