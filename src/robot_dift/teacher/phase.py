"""One training phase of a pretraining command on the step runner (`robot_dift.train.runner`).

The tiny teacher's VAE and U-Net phases and the encoder objectives all run here: a single-process
accelerate `Accelerator` (CPU unless CUDA is there), AdamW with a linear LR warmup (`lr_factor`),
the runner's gradient clipping, non-finite skip, EMA step, atomic checkpoints every
`save_every_s` seconds and at the end, resume, and an optional time budget; its progress bar counts
steps (the budget, when set, is shown beside them).
Every batch is a pure function of (seed, step) (`global_batch_indices`, keyed noise), so a resume
continues exactly without saving generator state. Every step is logged to `metrics.jsonl`; the
phase's loss curve is read back from it (it spans resumes).

A `HeldOut` evaluation runs before step s when s is a multiple of its `every` (so on the weights
after s steps: step 0 is the random start) and once after the last step, with the model in eval
mode and no gradient; its numbers are logged with step s's row (`held_out/<name>`), so the held-out
curve spans resumes as the loss curve does. Its draws must come from its own seeded generators:
the training batches are keyed, so an evaluation that leaves the weights and the global RNG alone
leaves the run bitwise unchanged.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from robot_dift.rng import key
from robot_dift.train.runner import METRICS_FILE, STATE_FILE, RunConfig, StepRunner, checkpoint_dirs

__all__ = [
    "HeldOut",
    "PhaseResult",
    "evaluating",
    "global_batch_indices",
    "keyed_uniform",
    "lr_factor",
    "run_phase",
]
HELD_OUT_PREFIX = "held_out/"  # metrics.jsonl keys of a phase's held-out evaluation


def global_batch_indices(step: int, num_samples: int, batch_size: int, seed: int) -> np.ndarray:
    """Stage I/II's `train.stages.global_batch_indices` (imported on first use: `train.stages` pulls in
    the whole policy stack, which `robot-dift pretrain-* --help` need not load)."""
    # lazy: keeps 'pretrain-*/distill-* --help' free of the diffusers model stack
    from robot_dift.train.stages import global_batch_indices as indices

    return indices(step, num_samples, batch_size, seed)


def lr_factor(step: int, warmup_steps: int) -> float:
    """Linear warmup from 1/warmup to 1 over `warmup_steps` optimizer steps, then constant."""
    if warmup_steps <= 0:
        return 1.0
    return min(1.0, (step + 1) / warmup_steps)


def keyed_uniform(
    seed: int, step: int, ids: Sequence[int], shape: Sequence[int], stream: int
) -> torch.Tensor:
    """(len(ids), *shape) uniform [0, 1) float32; row i depends on (seed, step, ids[i], stream) only
    (`robot_dift.rng.key`, as `KeyedRandom` draws its normals)."""
    rows = [
        torch.rand(tuple(shape), generator=torch.Generator().manual_seed(key(seed, step, int(i), stream)))
        for i in ids
    ]
    return torch.stack(rows)


def make_accelerator():
    from accelerate import Accelerator  # lazy: heavy dependency (accelerate)

    return Accelerator(cpu=not torch.cuda.is_available())


@contextlib.contextmanager
def evaluating(model: torch.nn.Module) -> Iterator[None]:
    """Eval mode and no gradient inside; the model's train/eval mode as it was afterwards."""
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad():
            yield
    finally:
        model.train(was_training)


@dataclass(frozen=True)
class HeldOut:
    """A phase's held-out evaluation: `measure() -> {name: value}` on the model as it is, every
    `every` steps (from step 0) and after the last step."""

    measure: Callable[[], Mapping[str, float]]
    every: int

    def __post_init__(self):
        if self.every < 1:
            raise ValueError(f"HeldOut.every must be >= 1, got {self.every=}")


@dataclass
class PhaseResult:
    """What a phase did, across resumes; `summary` is its block of the report."""

    steps: int
    resumed_from: int
    stopped_by: Literal["steps", "time_budget"]
    seconds: float  # wall time of this call's training loop
    train_seconds_total: float  # across resumes
    skipped_nonfinite: int
    rows: list[dict[str, float]] = field(default_factory=list)  # metrics.jsonl, one row per step
    held_out_last: dict[str, float] | None = None  # the HeldOut's numbers after the last step

    def held_out_curve(self, names: Sequence[str], digits: int = 6) -> list[list[float]]:
        """[step, *names] of every held-out evaluation, on the weights after `step` steps: those logged
        during training (across resumes) and the one after the last step."""
        if self.held_out_last is None:
            raise ValueError("this phase ran without a HeldOut evaluation")
        keys = [HELD_OUT_PREFIX + n for n in names]
        points = [  # a row's step counts the step it logs, whose evaluation ran before it
            [int(r["step"]) - 1, *(r[k] for k in keys)] for r in self.rows if all(k in r for k in keys)
        ]
        points.append([self.steps, *(self.held_out_last[n] for n in names)])
        return [[s, *(round(float(v), digits) for v in values)] for s, *values in points]

    def summary(self, columns: Mapping[str, str], points: int = 40) -> dict[str, Any]:
        """Steps, speed and a downsampled loss curve (mean of each window of steps); `columns` maps
        a report name to its metrics key (e.g. {"loss": "loss/total"})."""
        names = list(columns)
        arr = np.asarray(
            [[r["step"], *(r.get(columns[n], np.nan) for n in names)] for r in self.rows], dtype=np.float64
        ).reshape(-1, 1 + len(names))
        curve = []
        if len(arr):
            for part in np.array_split(arr, min(points, len(arr))):
                curve.append([int(part[-1, 0])] + [round(float(v), 6) for v in part[:, 1:].mean(0)])
        new = self.steps - self.resumed_from

        def mean_of(part: np.ndarray) -> dict[str, float] | None:
            return (
                dict(zip(names, (round(float(v), 6) for v in part.mean(0)), strict=True))
                if len(part)
                else None
            )

        k = max(1, len(arr) // 10)
        return {
            "steps": self.steps,
            "resumed_from": self.resumed_from,
            "stopped_by": self.stopped_by,
            "seconds": round(self.seconds, 2),
            "train_seconds_total": round(self.train_seconds_total, 2),
            "steps_per_s": round(new / self.seconds, 4) if self.seconds > 0 and new > 0 else None,
            "skipped_nonfinite": self.skipped_nonfinite,
            "first_10pct": mean_of(arr[:k, 1:]),
            "last_10pct": mean_of(arr[-k:, 1:]),
            "curve_columns": ["step", *names],
            "curve": curve,
        }


def read_metrics(run_dir: Path) -> list[dict[str, float]]:
    path = run_dir / METRICS_FILE
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def checkpoint_extra(run_dir: Path) -> dict[str, Any] | None:
    """The `extra_state` of a phase's newest checkpoint (None: no checkpoint)."""
    checkpoints = checkpoint_dirs(run_dir)
    if not checkpoints:
        return None
    return json.loads((checkpoints[-1] / STATE_FILE).read_text()).get("extra", {})


def run_phase(
    name: str,
    run_dir: Path,
    model: torch.nn.Module,
    step_fn: Callable[[int, Any], tuple[torch.Tensor, Mapping[str, Any]]],
    *,
    steps: int,
    lr: float,
    seed: int,
    warmup_steps: int = 0,
    lr_lambda: Callable[[int], float] | None = None,
    weight_decay: float = 0.0,
    decay_1d: bool = True,
    grad_clip: float | None = 1.0,
    budget_s: float | None = None,
    reserve_steps: float = 0.0,
    ema: Any | None = None,
    extra_state: Mapping[str, Any] | None = None,
    save_every_s: float | None = 60.0,
    config: Any | None = None,
    progress: bool = True,
    accelerator: Any | None = None,
    held_out: HeldOut | None = None,
) -> PhaseResult:
    """Train `model` (its parameters that require grad) for `steps` optimizer steps or `budget_s`
    seconds, resuming from `run_dir`'s newest checkpoint; `step_fn(step, accelerator) -> (loss, logs)`.

    `decay_1d=False` exempts 1-d parameters (biases, norms) from weight decay. The LR is `lr` times
    `lr_lambda(step)` (default: the linear warmup `lr_factor`). `held_out`: an evaluation every
    `held_out.every` steps and after the last (module docstring). Returns the phase's result
    (curves across resumes)."""

    def measure() -> dict[str, float]:
        with evaluating(model):
            return {k: float(v) for k, v in held_out.measure().items()}

    if steps == 0:  # nothing to train (the model keeps its initial weights)
        return PhaseResult(0, 0, "steps", 0.0, 0.0, 0, held_out_last=measure() if held_out else None)

    def train_step(step: int, acc) -> tuple[torch.Tensor, Mapping[str, Any]]:
        due = held_out is not None and step % held_out.every == 0
        logs = {HELD_OUT_PREFIX + k: v for k, v in measure().items()} if due else {}
        loss, step_logs = step_fn(step, acc)
        return loss, {**step_logs, **logs}

    acc = accelerator or make_accelerator()
    params = [p for p in model.parameters() if p.requires_grad]
    groups = [{"params": params}]
    if not decay_1d:  # biases, norm weights (and other 1-d parameters) without weight decay, as DINO
        groups = [
            {"params": [p for p in params if p.ndim > 1]},
            {"params": [p for p in params if p.ndim <= 1], "weight_decay": 0.0},
        ]
    optimizer = torch.optim.AdamW(groups, lr=lr, weight_decay=weight_decay)
    schedule = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lr_lambda or (lambda s: lr_factor(s, warmup_steps))
    )
    model, optimizer = acc.prepare(model, optimizer)
    run = RunConfig(
        out=str(run_dir),
        steps=steps,
        seed=seed,
        log_every=1,
        save_every=steps,  # ... and at the end; by time with `save_every_s`
        save_every_s=save_every_s,
        keep_checkpoints=1,
        time_budget_s=budget_s,
        tracker="none",
    )
    runner = StepRunner(
        run, acc, model, optimizer, schedule, ema, grad_clip=grad_clip, name=name, config=config,
        extra_state=extra_state, reserve_steps=reserve_steps, progress=progress,
    )  # fmt: skip
    try:
        result = runner.run(lambda step, micro: train_step(step, acc), resume=True)
    finally:
        model.eval()
    totals = result["totals"]
    return PhaseResult(
        steps=result["steps"],
        resumed_from=result["resumed_from"],
        stopped_by="time_budget" if result["stopped_early"] else "steps",
        seconds=result["loop_s"],
        train_seconds_total=totals["train_s"],
        skipped_nonfinite=totals["skipped_steps"],
        rows=read_metrics(run_dir),
        held_out_last=measure() if held_out else None,
    )
