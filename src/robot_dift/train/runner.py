"""The one step runner of every training job: Stage I, Stage II and the tiny teacher's VAE and U-Net.

A job supplies its model, optimiser, LR schedule, an optional EMA and one function

    step_fn(step, micro) -> (loss, logs)     # the loss of micro-batch `micro` of optimiser step `step`

and the runner owns everything else, in one place:

- the step clock (absolute optimiser steps, continued across resumes) and gradient accumulation
  (`grad_accum` micro-batches per step, DDP gradient sync only on the last);
- bf16 autocast (accelerate), gradient clipping, skipping (and counting) a step whose gradient
  norm is not finite, the LR schedule and the EMA update;
- logging: `<out>/metrics.jsonl` (one JSON line per logged step; on resume the lines of steps
  after the checkpoint are dropped, so a re-run step is never logged twice) and the tracker;
- checkpoints: every `save_every` steps (and/or `save_every_s` seconds) and at the end, written by
  accelerate into a temporary folder that is renamed into place (a crash never leaves a partial
  checkpoint); stale temporary folders of this run are removed; the last `keep_checkpoints` are kept;
- resume from the newest checkpoint (model, optimiser, LR schedule, EMA, RNG states, counters);
- a wall-clock budget on the loop (`time_budget_s`, optionally reserving time for `reserve_steps`
  more steps' worth of work after it, e.g. an evaluation), shown by the progress bar;
- totals that survive resumes (steps run, training seconds), returned as the summary.

    runner = StepRunner(run_config, accelerator, model, optimizer, lr_schedule, ema, name="stage1")
    summary = runner.run(step_fn, resume=True)

`train_config.json` (the job's resolved config) is written next to every checkpoint.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import torch
from tqdm.auto import tqdm

from robot_dift.config import Config
from robot_dift.io_utils import publish_dir, write_json_atomic, write_text_atomic
from robot_dift.train_config import RunConfig  # re-exported: defined below the presets, which resolve it

StepFn = Callable[[int, int], tuple[torch.Tensor, Mapping[str, Any]]]
CHECKPOINTS = "checkpoints"
STATE_FILE = "train_state.json"
CONFIG_FILE = "train_config.json"
METRICS_FILE = "metrics.jsonl"


def checkpoint_dirs(out: str | os.PathLike) -> list[Path]:
    """Complete checkpoints of a run folder, oldest first."""
    root = Path(out) / CHECKPOINTS
    if not root.is_dir():
        return []
    return sorted(
        (p for p in root.iterdir() if p.name.startswith("step_") and (p / STATE_FILE).is_file()),
        key=lambda p: int(p.name.split("_")[1]),
    )


def truncate_metrics(path: Path, step: int) -> int:
    """Drop the lines of steps after `step` (logged by a run that was then interrupted); returns how many."""
    if not path.is_file():
        return 0
    keep, dropped = [], 0
    for line in path.read_text().splitlines():
        if not line.strip():
            continue
        try:
            row_step = json.loads(line).get("step", 0)
        except json.JSONDecodeError:  # a torn last line
            dropped += 1
            continue
        if row_step <= step:
            keep.append(line)
        else:
            dropped += 1
    if dropped:
        write_text_atomic(path, "".join(x + "\n" for x in keep), fsync=False)
    return dropped


def remove_stale_temporaries(out: Path) -> list[str]:
    """Temporary folders/files left in `out` (and its checkpoints) by an interrupted write."""
    removed = []
    for root in (out, out / CHECKPOINTS):
        if not root.is_dir():
            continue
        for p in root.iterdir():
            if p.name.startswith(".") and (".tmp" in p.name or ".old-" in p.name):
                shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)
                removed.append(str(p))
    return removed


class _Progress:
    """A tqdm bar over steps (a time budget, when there is one, is shown beside it: it may stop the run
    first). Its ETA is tqdm's exponential moving average of the step rate (smoothing 0.05: over about
    the last 20 refreshes), so one slow step (a checkpoint save) does not swing it."""

    def __init__(self, name: str, start: int, steps: int, budget: float | None, enabled: bool):
        self.start, self.steps, self.budget = start, steps, budget
        self.bar = tqdm(
            total=steps, initial=start, desc=name, unit="step", smoothing=0.05, disable=not enabled
        )

    def update(self, step: int, elapsed: float, postfix: dict) -> None:
        if self.budget is not None:
            postfix = {**postfix, "budget": f"{min(elapsed, self.budget):.0f}/{self.budget:.0f}s"}
        self.bar.update(step - self.bar.n)
        if postfix:
            self.bar.set_postfix(postfix, refresh=False)

    def close(self) -> None:
        self.bar.close()


class StepRunner:
    def __init__(
        self,
        run: RunConfig,
        accelerator: Any,
        model: torch.nn.Module,
        optimizer: torch.optim.Optimizer,
        lr_schedule: Any,
        ema: Any | None = None,
        *,
        grad_accum: int = 1,
        grad_clip: float | None = 1.0,
        name: str = "train",
        config: Config | None = None,
        extra_state: Mapping[str, Any] | None = None,
        reserve_steps: float = 0.0,
        progress: bool = True,
        t_job: float | None = None,
    ):
        """`model`, `optimizer` are already `accelerator.prepare`d. `config` (the job's resolved
        config) is written next to every checkpoint. `extra_state`: JSON facts a resume must match
        (e.g. the data a teacher phase trains on). `t_job`: when the job started (perf_counter), so
        `wall_s` in the metrics includes its set-up (e.g. building feature caches)."""
        if grad_accum < 1:
            raise ValueError(f"grad_accum={grad_accum} must be >= 1")
        self.run_config, self.accelerator = run, accelerator
        self.model, self.optimizer, self.lr_schedule, self.ema = model, optimizer, lr_schedule, ema
        self.grad_accum, self.grad_clip, self.name = grad_accum, grad_clip, name
        self.config, self.extra_state = config, dict(extra_state or {})
        self.reserve_steps, self.progress = reserve_steps, progress
        self.t_job = time.perf_counter() if t_job is None else t_job  # metrics' wall_s counts from here
        self.out = Path(run.out)
        self.params = [p for p in accelerator.unwrap_model(model).parameters() if p.requires_grad]
        accelerator.register_for_checkpointing(lr_schedule)
        if ema is not None:
            accelerator.register_for_checkpointing(ema)
        self.step = 0
        self.totals = {"steps_run": 0, "train_s": 0.0, "skipped_steps": 0}

    # -- checkpoints -----------------------------------------------------------------------------
    def _state(self) -> dict[str, Any]:
        return {"step": self.step, **self.totals, "extra": self.extra_state}

    def save_checkpoint(self) -> Path:
        """Every process writes its part into a temporary folder that the main process renames."""
        acc = self.accelerator
        path = self.out / CHECKPOINTS / f"step_{self.step:08d}"
        tmp = path.with_name(f".{path.name}.tmp")  # no pid: every process writes into the same folder
        if acc.is_main_process:
            shutil.rmtree(tmp, ignore_errors=True)
            tmp.mkdir(parents=True)
        acc.wait_for_everyone()
        acc.save_state(str(tmp), safe_serialization=True)
        acc.wait_for_everyone()
        if acc.is_main_process:
            write_json_atomic(tmp / STATE_FILE, self._state())
            if self.config is not None:
                write_json_atomic(tmp / CONFIG_FILE, self.config.to_dict())
            publish_dir(tmp, path)
            for old in checkpoint_dirs(self.out)[: -self.run_config.keep_checkpoints]:
                shutil.rmtree(old, ignore_errors=True)
        acc.wait_for_everyone()
        return path

    def resume(self) -> bool:
        """Load the newest checkpoint (if any); returns whether one was loaded."""
        checkpoints = checkpoint_dirs(self.out)
        if not checkpoints:
            return False
        latest = checkpoints[-1]
        state = json.loads((latest / STATE_FILE).read_text())
        if state.get("extra", {}) != self.extra_state:
            raise ValueError(
                f"{latest} was trained on other inputs ({state.get('extra')} != {self.extra_state}); "
                f"use another output folder or the original inputs"
            )
        self.accelerator.load_state(str(latest))
        self.step = int(state["step"])
        self.totals = {k: type(v)(state.get(k, v)) for k, v in self.totals.items()}
        if self.accelerator.is_main_process:
            dropped = truncate_metrics(self.out / METRICS_FILE, self.step)
            if dropped:
                self.accelerator.print(
                    f"{self.name}: dropped {dropped} metric lines logged after step {self.step}"
                )
        self.accelerator.print(f"{self.name}: resumed from {latest} at step {self.step}")
        return True

    # -- the loop ----------------------------------------------------------------------------------
    def run(self, step_fn: StepFn, resume: bool = False) -> dict[str, Any]:
        """Run (or resume) to `run.steps` or the time budget; returns the summary (totals across resumes)."""
        acc, run = self.accelerator, self.run_config
        if acc.is_main_process:
            self.out.mkdir(parents=True, exist_ok=True)
            remove_stale_temporaries(self.out)
        acc.wait_for_everyone()
        if resume:
            self.resume()
        elif checkpoint_dirs(self.out):
            raise FileExistsError(
                f"{self.out} already has checkpoints ({checkpoint_dirs(self.out)[-1].name}); pass --resume "
                "to continue or choose another --out"
            )
        start = self.step
        bar = _Progress(self.name, start, run.steps, run.time_budget_s, self.progress and acc.is_main_process)
        self.model.train()
        t_loop = last_save = time.perf_counter()
        base_s, base_steps = self.totals["train_s"], self.totals["steps_run"]
        steps_run, stopped_early, elapsed = 0, False, 0.0
        try:
            while self.step < run.steps:
                logs_acc: dict[str, float] = {}
                for micro in range(self.grad_accum):
                    no_sync = acc.num_processes > 1 and micro < self.grad_accum - 1
                    ctx = acc.no_sync(self.model) if no_sync else contextlib.nullcontext()
                    with ctx, acc.autocast():
                        loss, logs = step_fn(self.step, micro)
                        acc.backward(loss / self.grad_accum)
                    for k, v in logs.items():
                        logs_acc[k] = logs_acc.get(k, 0.0) + float(v) / self.grad_accum
                grad_norm = self._clip()
                if math.isfinite(grad_norm):
                    self.optimizer.step()
                    if self.ema is not None:
                        self.ema.step(self.params)
                else:
                    self.totals["skipped_steps"] += 1  # non-finite loss or gradient: skipped, counted
                self.optimizer.zero_grad(set_to_none=True)
                self.lr_schedule.step()
                self.step += 1
                steps_run += 1
                elapsed = time.perf_counter() - t_loop
                self.totals["train_s"], self.totals["steps_run"] = base_s + elapsed, base_steps + steps_run
                budget_hit = run.time_budget_s is not None and (
                    elapsed + self.reserve_steps * elapsed / steps_run >= run.time_budget_s
                )
                budget_hit = bool(acc.reduce(torch.tensor(float(budget_hit), device=acc.device), "max"))
                last = self.step == run.steps or budget_hit
                postfix = {}
                if self.step % run.log_every == 0 or last:
                    logs_acc.update(
                        grad_norm=grad_norm,
                        lr=self.lr_schedule.get_last_lr()[0],
                        skipped_steps=self.totals["skipped_steps"],
                    )
                    logs_acc = {
                        k: float(acc.reduce(torch.tensor(float(v), device=acc.device), "mean"))
                        for k, v in logs_acc.items()
                    }
                    self._log(logs_acc, elapsed)
                    postfix = {"loss": f"{logs_acc.get('loss/total', float('nan')):.4f}"}
                bar.update(self.step, elapsed, postfix)
                save_due = self.step % run.save_every == 0 or (
                    run.save_every_s is not None and time.perf_counter() - last_save >= run.save_every_s
                )
                if save_due or last:
                    self.save_checkpoint()
                    last_save = time.perf_counter()
                if budget_hit and self.step < run.steps:
                    stopped_early = True
                    acc.print(
                        f"{self.name}: time budget {run.time_budget_s} s reached at step {self.step}/{run.steps}"
                    )
                    break
        finally:
            bar.close()
        return {
            "steps": self.step,
            "steps_run": steps_run,
            "resumed_from": start,
            "stopped_early": stopped_early,
            "loop_s": elapsed,
            "step_s": elapsed / steps_run if steps_run else None,
            "totals": dict(self.totals),
            "num_processes": acc.num_processes,
        }

    def _clip(self) -> float:
        """Clip the global gradient norm (when `grad_clip` is set) and return it (NaN if non-finite)."""
        if self.grad_clip is not None:
            norm = self.accelerator.clip_grad_norm_(self.params, self.grad_clip)
        else:
            grads = [p.grad for p in self.params if p.grad is not None]
            norm = torch.nn.utils.get_total_norm(grads) if grads else torch.tensor(0.0)
        return float(norm) if norm is not None else float("nan")

    def _log(self, logs: dict[str, float], elapsed: float) -> None:
        acc = self.accelerator
        if self.run_config.tracker != "none":
            acc.log(logs, step=self.step)
        if acc.is_main_process:
            wall = time.perf_counter() - self.t_job
            row = {"step": self.step, "wall_s": wall, "loop_s": elapsed, **logs}
            with open(self.out / METRICS_FILE, "a") as f:
                f.write(json.dumps(row) + "\n")
