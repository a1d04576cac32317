"""`robot-dift quickstart`: the whole method at CPU scale, end to end, one function per step.

    1. demos      scripted-expert MetaWorld demonstrations: a pretraining task set (the stand-in
                  for DROID) and a disjoint target set with a button and an insertion task
    2. teacher    the tiny latent diffusion teacher (VAE + text-conditioned U-Net) pretrained on
                  pretraining-set frames: the CPU stand-in for SD2.1; checked against trivial
                  baselines (mean frame, predicting zero noise) before anything uses it
    3. stage1     Stage I on the pretraining set: Student + S2-FPN + readout + policy, with the
                  annealed alignment to the frozen Teacher (Eq. 4)
    4. stage2     Stage II on the target set with the Student frozen (its maps cached per frame),
                  and, in parallel with the same step count, data and inputs, the reference: the
                  same diffusion policy with Diffusion Policy's ResNet-18-GN image encoder trained
                  from scratch
    5. eval       closed-loop evaluation of both on held-out layouts of the target set
    6. report     a per-task success table (k/n, Wilson 95% intervals), results.json, training curves

Every stage runs for a step count (`--budget` instead gives each a wall-clock budget, as before
2026-12-22), so the same command gives the same results file on an idle and on a loaded machine,
apart from its wall times (`wall_time_s`). Re-running the same command resumes: finished steps are
skipped, training stages continue from their checkpoints. `--dry-run` prints the plan, marks what
is already done and estimates the time of the rest.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from robot_dift.config import save_config
from robot_dift.errors import UserFacingError
from robot_dift.io_utils import write_json_atomic, write_text_atomic
from robot_dift.train.config import TrainConfig

PRETRAIN_TASKS = ("drawer-open-v3", "button-press-v3", "door-open-v3", "window-open-v3")
TARGET_TASKS = ("button-press-topdown-v3", "peg-insert-side-v3")
RESULTS_FILE = "results.json"
# config fields that do not change what a run computes (a resume may change them)
_RUN_ONLY_FIELDS = ("out", "workers", "allow_weak_teacher", "eval_batch_episodes")


class WeakTeacherError(UserFacingError, RuntimeError):
    """The stand-in teacher does not beat a trivial baseline (the message says what to do)."""


@dataclass
class QuickstartConfig:
    out: str = "runs/quickstart"
    preset: str = "tiny"
    pretrain_tasks: tuple[str, ...] = PRETRAIN_TASKS
    target_tasks: tuple[str, ...] = TARGET_TASKS
    pretrain_episodes: int = 8  # demos per pretraining task
    target_episodes: int = 25  # demos per target task
    image_size: int = 64
    cameras: tuple[str, ...] = ("corner", "gripperPOV")
    # proprioception (end-effector xyz + gripper) on for both policies. The paper's preset has it off;
    # at 25 demos and 64 px it was worth 0.30 -> 0.60 on the button task here (docs/quickstart.md).
    use_state: bool = True
    # Step counts: calibrated so that an idle 2-core machine finishes in about 30 minutes
    # (docs/quickstart.md, "How the step counts were chosen").
    teacher_vae_steps: int = 120
    teacher_unet_steps: int = 50
    teacher_random_frames: int = 600
    teacher_frame_stride: int = 2  # every 2nd demo frame: neighbouring frames are near-duplicates
    # small VAE batches won per second of training: 100 s gave held-out MSE 0.032 (batch 32, 73 steps),
    # 0.023 (16, 140) and 0.016 (8, 280) here; the mean frame scores 0.070 (docs/quickstart.md)
    teacher_vae_batch: int = 8
    teacher_warmup_steps: int = 5
    stage1_steps: int = 40
    stage1_batch: int = 16
    stage2_steps: int = 800  # also the reference policy's steps (they train side by side)
    stage2_batch: int = 32
    # --budget: wall-clock budgets instead of step counts (the step counts become caps; the teacher's
    # VAE gets teacher_vae_fraction of its budget). Not reproducible under load.
    budget: bool = False
    teacher_budget_s: float = 420.0  # includes rendering the random-layout frames and encoding latents
    teacher_vae_fraction: float = 0.3
    stage1_budget_s: float = 240.0
    stage2_budget_s: float = 540.0
    # Policy training at CPU scale (Stage II and the reference alike): a few thousand steps instead
    # of the paper's hundreds of epochs, so a larger learning rate than Table S1's 1e-4, and each
    # observation encoding reused for several noise draws of the diffusion loss.
    policy_lr: float = 1e-3
    noise_samples: int = 4
    reference_width: int = 32  # ResNet-18 layout at half width ("ResNet-18/2"); 64 = full ResNet-18
    ddim_steps: int = 8
    eval_episodes: int = 50  # held-out layouts per target task (the paper's 50)
    eval_batch_episodes: int = 8  # episodes a worker plans for in one policy call
    eval_max_steps: int = 250
    workers: int = 2
    seed: int = 0
    allow_weak_teacher: bool = False  # continue past a teacher that fails its baseline check (warned)
    sd_source: str | None = None  # --preset paper: local SD2.1 folder (skips teacher pretraining)
    extra_data: tuple[str, ...] = field(default_factory=tuple)  # more pretraining data (e.g. DROID LeRobot)

    def __post_init__(self):
        self.pretrain_tasks, self.target_tasks = tuple(self.pretrain_tasks), tuple(self.target_tasks)
        self.cameras, self.extra_data = tuple(self.cameras), tuple(self.extra_data)
        overlap = set(self.pretrain_tasks) & set(self.target_tasks)
        if overlap:
            raise ValueError(
                f"pretraining and target task sets must be disjoint; both contain {sorted(overlap)}"
            )
        from robot_dift.sim.suites import check_task

        for task in self.pretrain_tasks + self.target_tasks:
            check_task(task)
        if self.preset == "paper" and not self.sd_source:
            raise ValueError(
                "--preset paper runs Stage I from SD2.1: give --sd-source (hub id or local diffusers "
                "folder); the tiny teacher pretraining is for the tiny preset only"
            )
        for name in (
            "pretrain_episodes",
            "target_episodes",
            "eval_episodes",
            "teacher_vae_steps",
            "teacher_unet_steps",
            "teacher_vae_batch",
            "stage1_steps",
            "stage1_batch",
            "stage2_steps",
            "stage2_batch",
            "workers",
            "noise_samples",
            "eval_max_steps",
        ):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}={getattr(self, name)} must be >= 1")
        if self.teacher_random_frames < 0:
            raise ValueError(f"teacher_random_frames={self.teacher_random_frames} must be >= 0")
        if not self.policy_lr > 0:
            raise ValueError(f"policy_lr={self.policy_lr} must be > 0")
        for name in ("teacher_budget_s", "stage1_budget_s", "stage2_budget_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}={getattr(self, name)} must be > 0 seconds")
        if not 0.0 < self.teacher_vae_fraction < 1.0:
            raise ValueError(f"teacher_vae_fraction={self.teacher_vae_fraction} must be in (0, 1)")

    def content(self) -> dict[str, Any]:
        """The fields that decide the results (a resume must match them)."""
        return {k: v for k, v in json.loads(json.dumps(asdict(self))).items() if k not in _RUN_ONLY_FIELDS}


def _paths(cfg: QuickstartConfig) -> dict[str, Path]:
    out = Path(cfg.out)
    return {
        "pretrain_demos": out / "demos" / "pretrain.hdf5",
        "target_demos": out / "demos" / "target.hdf5",
        "teacher": out / "teacher",
        "teacher_folder": Path(cfg.sd_source) if cfg.sd_source else out / "teacher",  # Stage I's Teacher
        "stage1": out / "stage1",
        "stage2": out / "stage2",
        "reference": out / "reference",
        "eval": out / "eval",
    }


def _log(msg: str) -> None:
    print(f"[quickstart {time.strftime('%H:%M:%S')}] {msg}", flush=True)


def train_config(cfg: QuickstartConfig, paths: dict, name: str) -> TrainConfig:
    """The complete config of one training lane ("stage1", "stage2", "reference").

    Stage II and the reference share everything but the encoder and its readout: the same data,
    inputs, step count (and budget, with --budget), optimiser and policy head (the fairness
    contract of the table). Stage I's config needs the teacher folder and Stage II's the Stage I
    export, so each is resolved when its lane starts."""
    from robot_dift.presets import resolve_train

    stage1 = name == "stage1"
    budget = (cfg.stage1_budget_s if stage1 else cfg.stage2_budget_s) if cfg.budget else None
    overrides = {
        "run.steps": cfg.stage1_steps if stage1 else cfg.stage2_steps,
        "optim.batch_size": cfg.stage1_batch if stage1 else cfg.stage2_batch,
        "run.time_budget_s": budget,
        "run.seed": cfg.seed,
        "run.num_threads": 1,  # two lanes share the two cores without contention
        "run.log_every": 10,
        "run.save_every": 250,
        "data.cameras": cfg.cameras,
        "policy.image_size": cfg.image_size,
        "policy.use_state": cfg.use_state,
        "policy.head.num_inference_steps": cfg.ddim_steps,
    }
    data = (str(paths["target_demos"]),)
    if stage1:
        data = (str(paths["pretrain_demos"]), *map(str, cfg.extra_data))
        kwargs = {"encoder": "robot-dift", "encoder_source": str(paths["teacher_folder"])}
    else:
        overrides.update({"optim.lr": cfg.policy_lr, "policy.head.noise_samples_per_obs": cfg.noise_samples})
        if name == "stage2":
            kwargs = {"encoder_source": str(paths["stage1"] / "backbone_ema")}
        else:
            kwargs = {
                "encoder": "resnet18-gn",
                "encoder_fields": {"width": cfg.reference_width},
                "readout_kind": "native",
            }
    return resolve_train(
        "stage1" if stage1 else "stage2",
        cfg.preset,
        data=data,
        out=str(paths[name]),
        overrides=overrides,
        **kwargs,
    )


def _train_cmd(config: TrainConfig, out: Path) -> list[str]:
    """Write the lane's config next to its run folder and the command that trains from it."""
    config_file = out.with_suffix(".train_config.json")
    save_config(config, config_file)
    cmd = [
        sys.executable,
        "-m",
        "robot_dift.cli",
        "train",
        config.stage,
        "--config",
        str(config_file),
        "--quiet",
    ]
    if (out / "checkpoints").is_dir():
        cmd.append("--resume")
    return cmd


def _run(cmd: list[str], log: Path, threads: int) -> subprocess.Popen:
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}
    log.parent.mkdir(parents=True, exist_ok=True)
    f = open(log, "a")  # noqa: SIM115 - closed when the process is waited on
    proc = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, env=env)
    proc._log_file = f  # type: ignore[attr-defined]
    return proc


def _wait(proc: subprocess.Popen, log: Path, what: str) -> None:
    rc = proc.wait()
    proc._log_file.close()  # type: ignore[attr-defined]
    if rc != 0:
        tail = log.read_text()[-3000:] if log.exists() else ""
        raise RuntimeError(f"{what} failed (exit {rc}); log {log}:\n{tail}")


def _done(path: Path) -> bool:
    return path.exists()


def _cpu_s(usage) -> float:
    return float(usage.ru_utime + usage.ru_stime)


# -- the steps ---------------------------------------------------------------------------------------


def step_demos(cfg: QuickstartConfig, paths: dict) -> dict:
    from robot_dift.sim.demos import DemoConfig, format_summary, generate_demos

    summaries = {}
    for name, tasks, n in (
        ("pretrain", cfg.pretrain_tasks, cfg.pretrain_episodes),
        ("target", cfg.target_tasks, cfg.target_episodes),
    ):
        path = paths[f"{name}_demos"]
        if _done(path):
            _log(f"demos: {path} exists, skipped")
            continue
        summary = generate_demos(
            DemoConfig(
                tasks=tasks,
                episodes=n,
                out=str(path),
                image_size=cfg.image_size,
                cameras=cfg.cameras,
                seed=cfg.seed + (0 if name == "pretrain" else 1),
                workers=cfg.workers,
            )
        )
        print(format_summary(summary), flush=True)
        summaries[name] = summary
    return summaries


def teacher_steps(cfg: QuickstartConfig) -> dict[str, int]:
    """The teacher's step counts as run: the configured ones, or (--budget) caps its budget stops first."""
    if cfg.budget:
        return {"vae": 100_000, "unet": 100_000}
    return {"vae": cfg.teacher_vae_steps, "unet": cfg.teacher_unet_steps}


def step_teacher(cfg: QuickstartConfig, paths: dict) -> str:
    if cfg.sd_source:
        _log(f"teacher: using {cfg.sd_source} (no tiny-teacher pretraining)")
        return cfg.sd_source
    from robot_dift.teacher import pretrain_teacher

    if _done(paths["teacher"] / "robot_dift_source.json"):
        _log(f"teacher: {paths['teacher']} exists, skipped")
        return str(paths["teacher"])
    steps = teacher_steps(cfg)
    pretrain_teacher(
        [paths["pretrain_demos"], *cfg.extra_data],
        paths["teacher"],
        image_size=cfg.image_size,
        random_layout_frames=cfg.teacher_random_frames,
        time_budget_s=cfg.teacher_budget_s if cfg.budget else None,
        seed=cfg.seed,
        vae_steps=steps["vae"],
        unet_steps=steps["unet"],
        vae_batch_size=cfg.teacher_vae_batch,
        vae_time_fraction=cfg.teacher_vae_fraction,
        warmup_steps=cfg.teacher_warmup_steps,
        frame_stride=cfg.teacher_frame_stride,
    )
    return str(paths["teacher"])


def weak_teacher_advice(cfg: QuickstartConfig) -> str:
    more = (
        "a larger --teacher-budget"
        if cfg.budget
        else f"more steps (now --teacher-vae-steps {cfg.teacher_vae_steps} --teacher-unet-steps "
        f"{cfg.teacher_unet_steps})"
    )
    return (
        f"see {Path(cfg.out) / 'teacher' / 'samples.png'}; re-run with a new --out and {more}, or pass "
        "--allow-weak-teacher to continue with it anyway"
    )


def step_teacher_check(cfg: QuickstartConfig, paths: dict) -> dict:
    """The teacher against its trivial baselines (`teacher.baseline`); raises WeakTeacherError unless allowed.

    Returns the check's record for results.json (SD2.1 from --sd-source is not checked: its
    folder has no held-out report, and it is the real teacher, not a stand-in)."""
    if cfg.sd_source:
        return {"checked": False, "why": "SD2.1 from --sd-source: the real teacher, not a stand-in"}
    from robot_dift.teacher.baseline import check_teacher

    check = check_teacher(paths["teacher"])
    record = {"checked": True, **check.to_dict()}
    if check.passed:
        _log(
            f"teacher check: held-out reconstruction MSE {check.recon_mse:.4f} < mean frame "
            f"{check.mean_frame_mse:.4f}; denoising loss {check.denoise_loss:.4f} < predicting zero "
            f"{check.zero_prediction_loss:.4f}"
        )
        return record
    message = check.message(f"the tiny teacher in {paths['teacher']}", weak_teacher_advice(cfg))
    if not cfg.allow_weak_teacher:
        raise WeakTeacherError(message)
    record["warning"] = check.message(f"the tiny teacher in {paths['teacher']}")
    _log(f"WARNING (--allow-weak-teacher, continuing): {record['warning']}")
    return record


def _lane_cmd(cfg: QuickstartConfig, paths: dict, name: str) -> list[str]:
    return _train_cmd(train_config(cfg, paths, name), paths[name])


def _lane_done(paths: dict, name: str) -> bool:
    return (paths[name] / ("backbone_ema" if name == "stage1" else "policy")).exists()


class _Job:
    """A training subprocess (one torch thread: two of them share the two cores without contention).

    A watcher thread notes when the process exits and how much CPU time it used, so its wall time
    is its own even when the quickstart only waits for it later.
    """

    def __init__(self, name: str, cmd: list[str], paths: dict, wall: dict):
        import threading

        self.name, self.log, self.wall = name, paths[name].with_suffix(".log"), wall
        self.done = _lane_done(paths, name)
        self.t0 = self.t_end = time.perf_counter()
        self.cpu_s: float | None = None
        self.proc = None if self.done else _run(cmd, self.log, 1)
        self._watcher = None
        if self.proc is not None:
            self._watcher = threading.Thread(target=self._watch, daemon=True)
            self._watcher.start()
        _log(f"{name}: {'exists, skipped' if self.done else f'started (log {self.log})'}")

    def _watch(self) -> None:
        try:
            _, status, usage = os.wait4(self.proc.pid, 0)
            self.proc.returncode = os.waitstatus_to_exitcode(status)
            self.cpu_s = _cpu_s(usage)
        except ChildProcessError:  # reaped elsewhere: Popen.wait() has the exit code
            self.proc.wait()
        self.t_end = time.perf_counter()

    def wait(self) -> None:
        if self.proc is not None:
            self._watcher.join()
            _wait(self.proc, self.log, self.name)
            seconds = self.t_end - self.t0
            self.wall[self.name] = self.wall.get(self.name, 0.0) + seconds
            if self.cpu_s is not None:
                self.wall[f"{self.name}_cpu"] = self.wall.get(f"{self.name}_cpu", 0.0) + self.cpu_s
            _log(f"{self.name} done in {seconds:.0f} s")


def policy_names(cfg: QuickstartConfig) -> dict[str, str]:
    width = (
        "ResNet-18-GN"
        if cfg.reference_width == 64
        else f"ResNet-18-GN/{64 // cfg.reference_width} (width {cfg.reference_width})"
    )
    return {"stage2": "Robot-DIFT", "reference": f"DP {width}"}


def step_eval(cfg: QuickstartConfig, paths: dict, key: str, workers: int) -> dict:
    import functools

    from robot_dift.eval.rollout import evaluate
    from robot_dift.policy import load_policy

    return evaluate(
        functools.partial(load_policy, str(paths[key] / "policy")),
        cfg.target_tasks,
        episodes=cfg.eval_episodes,
        seed=cfg.seed,
        out_dir=paths["eval"] / key,
        workers=workers,
        batch_episodes=cfg.eval_batch_episodes,
        max_steps=cfg.eval_max_steps,
        policy_name=policy_names(cfg)[key],
        progress=True,
    )


def _success_rows(results: dict[str, dict]) -> list[dict]:
    from robot_dift.grid.stats import wilson

    rows = []
    for name, res in results.items():
        for task, t in res["tasks"].items():
            k, n = int(t["successes"]), int(t["episodes"])
            lo, hi = wilson(k, n)
            rows.append(
                {
                    "policy": name,
                    "task": task,
                    "success": t["success_rate"],
                    "successes": k,
                    "episodes": n,
                    "ci95": [round(lo, 4), round(hi, 4)],
                }
            )
    return rows


# train_summary.json fields that are wall-clock measurements (they go to results.json's wall_time_s)
_TIMING_FIELDS = ("data_prep_s", "train_s", "samples_per_s", "total_train_s", "total_samples_per_s")


def _split_timings(summary: dict | None) -> tuple[dict | None, dict]:
    if summary is None:
        return None, {}
    timed = {k: v for k, v in summary.items() if k in _TIMING_FIELDS or k.endswith("_seconds")}
    return {k: v for k, v in summary.items() if k not in timed}, timed


def weights_sha256(paths: dict) -> dict[str, str]:
    """SHA-256 of every weights file the run produced (teacher, Stage I export, both policies)."""
    out = {}
    for key in ("teacher", "stage1", "stage2", "reference"):
        root = (
            paths[key] if key == "teacher" else paths[key] / ("backbone_ema" if key == "stage1" else "policy")
        )
        if not root.is_dir():
            continue
        for f in sorted(root.rglob("*")):
            if f.is_file() and f.suffix in (".safetensors", ".pt", ".bin", ".pth"):
                out[f"{key}/{f.relative_to(root)}"] = hashlib.sha256(f.read_bytes()).hexdigest()
    return out


def resolved_precisions(cfg: QuickstartConfig) -> dict[str, dict]:
    """The precision each part of the run resolves to on this device (robot_dift.precision)."""
    import torch

    from robot_dift.teacher.diffusion import TeacherConfig, unet_precision, vae_precision
    from robot_dift.train.stages import train_precision

    device = "cuda" if torch.cuda.is_available() else "cpu"
    out: dict[str, dict] = {}
    if not cfg.sd_source:
        teacher = TeacherConfig()
        out["teacher_vae"] = vae_precision(teacher, device).as_dict()
        out["teacher_unet"] = unet_precision(teacher, device).as_dict()
    # what the training stages themselves resolve (the preset's preference, robot_dift.train.stages)
    out["train"] = train_precision(train_config(cfg, _paths(cfg), "reference")).as_dict()
    return out


def _teacher_record(cfg: QuickstartConfig, paths: dict) -> tuple[dict | None, dict]:
    """The teacher's steps and held-out figures (deterministic) and its wall times (not)."""
    if cfg.sd_source:
        return None, {}
    from robot_dift.teacher.pretrain import REPORT_FILE

    f = paths["teacher"] / REPORT_FILE
    if not f.is_file():
        return None, {}
    report = json.loads(f.read_text())
    record = {
        "vae_steps": report["vae"]["steps"],
        "unet_steps": report["unet"]["steps"],
        "vae_stopped_by": report["vae"]["stopped_by"],
        "unet_stopped_by": report["unet"]["stopped_by"],
        "held_out": report["held_out"],
        "shipped_weights": report["unet"]["shipped_weights"],
        "precision": {"vae": report["vae"].get("precision"), "unet": report["unet"].get("precision")},
    }
    timings = {
        **report.get("wall_time_s", {}),
        "vae_steps_per_s": report["vae"].get("steps_per_s"),
        "unet_steps_per_s": report["unet"].get("steps_per_s"),
    }
    return record, timings


def results_without_timings(results: dict) -> dict:
    """results.json minus what depends on the machine's speed and load (and the run folder's name):
    equal for two runs of the same command (the reproducibility contract, tests/test_quickstart.py)."""
    root = str(results["config"]["out"]).rstrip("/")

    def relative(v):  # the run folder's paths (exports, files written), named from the folder itself
        if isinstance(v, dict):
            return {k: relative(x) for k, x in v.items()}
        if isinstance(v, list):
            return [relative(x) for x in v]
        if isinstance(v, str):  # a path, or a message that names one
            return re.sub(re.escape(root) + r"(?![\w.-])", "<out>", v)
        return v

    out = {k: relative(v) for k, v in results.items() if k not in ("wall_time_s", "load")}
    out["config"] = {k: v for k, v in out["config"].items() if k != "out"}
    return out


def step_report(
    cfg: QuickstartConfig, paths: dict, results: dict, wall: dict, teacher_check: dict | None = None
) -> dict:
    rows = _success_rows(results)
    train, train_timings = {}, {}
    for key in ("stage1", "stage2", "reference"):
        f = paths[key] / "train_summary.json"
        train[key], train_timings[key] = _split_timings(json.loads(f.read_text()) if f.is_file() else None)
    teacher, teacher_timings = _teacher_record(cfg, paths)
    names = policy_names(cfg)
    steps = {
        "teacher_vae": teacher["vae_steps"] if teacher else None,
        "teacher_unet": teacher["unet_steps"] if teacher else None,
        **{key: (train[key] or {}).get("steps") for key in ("stage1", "stage2", "reference")},
        "eval_episodes_per_task": cfg.eval_episodes,
    }
    warnings = [teacher_check["warning"]] if teacher_check and teacher_check.get("warning") else []
    out = Path(cfg.out)
    files = {
        "results_json": str(out / RESULTS_FILE),
        "results_md": str(out / "results.md"),
        "training_curves_png": str(out / "training_curves.png"),
        **({} if cfg.sd_source else {"teacher_samples_png": str(paths["teacher"] / "samples.png")}),
    }
    report = {
        "rows": rows,
        "averages": {name: res["average"] for name, res in results.items()},
        "mode": "budget" if cfg.budget else "steps",
        "steps": steps,
        "teacher": teacher,
        "teacher_check": teacher_check,
        "warnings": warnings,
        "precision": resolved_precisions(cfg),
        "inputs": {
            "cameras": list(cfg.cameras),
            "image_size": cfg.image_size,
            "proprioception": cfg.use_state,
        },
        "train": train,
        "weights_sha256": weights_sha256(paths),
        "config": asdict(cfg),
        "files": files,
        "wall_time_s": {**wall, "teacher_detail": teacher_timings, "train_detail": train_timings},
        "load": _machine(),
        "note": (
            "tiny preset: the teacher is the project's own small LDM pretrained on simulator frames, the CPU "
            "stand-in for SD2.1; success figures are what this run measured. Apart from wall_time_s and load, "
            "this file is the same for every run of the same command (step counts, not time budgets)"
            if not cfg.budget
            else "--budget: time-budgeted stages; the step counts under 'steps' depend on the machine's load"
        ),
    }
    write_json_atomic(out / RESULTS_FILE, report)
    _plot_curves(paths, names, out / "training_curves.png")
    table = format_summary(report, cfg)
    write_text_atomic(out / "results.md", table + "\n")
    print(table, flush=True)
    return report


def format_summary(report: dict, cfg: QuickstartConfig) -> str:
    """The final table: k/n, rate and Wilson 95% interval per policy and task, steps, warnings, files."""
    lines = [
        f"inputs for both policies: cameras {', '.join(cfg.cameras)} at {cfg.image_size} px, proprioception "
        f"{'on' if cfg.use_state else 'off'}; {cfg.eval_episodes} held-out layouts per task",
        f"{'policy':<34}{'task':<28}{'k/n':>8}{'rate':>7}  {'Wilson 95%':<14}",
    ]
    for r in report["rows"]:
        lo, hi = r["ci95"]
        lines.append(
            f"{r['policy']:<34}{r['task']:<28}{r['successes']:>4}/{r['episodes']:<3}{r['success']:>7.2f}  "
            f"[{lo:.2f}, {hi:.2f}]"
        )
    for name, avg in report["averages"].items():
        lines.append(f"{name:<34}{'average':<28}{'':>8}{avg:>7.2f}")
    s = report["steps"]
    lines.append(
        "steps: "
        + (
            f"teacher VAE {s['teacher_vae']}, U-Net {s['teacher_unet']}; "
            if s["teacher_vae"] is not None
            else ""
        )
        + f"Stage I {s['stage1']}, Stage II {s['stage2']}, reference {s['reference']}"
        + (" (time-budgeted)" if report["mode"] == "budget" else "")
    )
    check = report.get("teacher_check") or {}
    if check.get("checked"):
        lines.append(
            f"teacher held out: reconstruction MSE {check['recon_mse']:.4f} (mean frame {check['mean_frame_mse']:.4f}), "
            f"denoising loss {check['denoise_loss']:.4f} (predicting zero {check['zero_prediction_loss']:.4f})"
        )
    wall = report["wall_time_s"]
    lines.append(
        "wall time (s): "
        + ", ".join(
            f"{k} {v:.0f}" for k, v in wall.items() if isinstance(v, (int, float)) and not k.endswith("_cpu")
        )
    )
    for w in report["warnings"]:
        lines.append(f"WARNING: {w}")
    lines.append("written:")
    lines.extend(f"  {v}" for v in report["files"].values())
    return "\n".join(lines)


def _machine() -> dict:
    try:
        from robot_dift.precision import cpu_capability

        cpu = cpu_capability()
    except Exception as err:  # noqa: BLE001 - a record, not a requirement
        cpu = {"error": str(err)}
    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    return {"loadavg_1_5_15_at_report": list(load) if load else None, "cpus": os.cpu_count(), **cpu}


def _plot_curves(paths: dict, names: dict, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def rows(key):
        f = paths[key] / "metrics.jsonl"
        return [json.loads(x) for x in f.read_text().splitlines() if x.strip()] if f.is_file() else []

    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    s1 = rows("stage1")
    if s1:
        ax = axes[0]
        ax.plot([r["step"] for r in s1], [r["loss/policy"] for r in s1], label="policy loss")
        ax.plot([r["step"] for r in s1], [r["loss/align"] for r in s1], label="alignment loss")
        ax2 = ax.twinx()
        ax2.plot([r["step"] for r in s1], [r["lambda"] for r in s1], "k--", label="lambda(t)")
        ax2.set_ylabel("lambda(t)")
        ax.set_title("Stage I (pretraining set)")
        ax.set_xlabel("step")
        ax.legend(loc="upper right")
        axes[1].set_title("Stage I: raw Student-Teacher cosine")
        for k in ("us3", "us6", "us8"):
            if f"raw_cos/{k}" in s1[0]:
                axes[1].plot([r["step"] for r in s1], [r[f"raw_cos/{k}"] for r in s1], label=k)
        axes[1].set_xlabel("step")
        axes[1].legend()
    for key in ("stage2", "reference"):
        r = rows(key)
        if r:
            axes[2].plot([x["wall_s"] for x in r], [x["loss/policy"] for x in r], label=names[key])
    axes[2].set_title("Stage II vs reference (target set)")
    axes[2].set_xlabel("wall time since the stage started (s), feature caching included")
    axes[2].set_ylabel("policy loss")
    axes[2].set_yscale("log")
    axes[2].legend()
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)


# -- plan / run ------------------------------------------------------------------------------------------

# Per-step costs on the 2-core reference machine (AMD EPYC, AVX2, fp32), in wall seconds with the two
# training lanes side by side, one core each: measured in the step-counted run of 2026-12-22 07:35-08:05
# UTC (docs/measured/quickstart_run_2026-12-22.json; docs/quickstart.md, "How the step counts were
# chosen"). The estimates of `--dry-run` and the basis of the default step counts.
_EST = {
    "demo_episode_s": 1.8,  # per episode and worker, 64 px, two cameras (82 demos, 2 workers: 73 s)
    "teacher_setup_s": 140.0,  # frames (600 rendered random layouts), latents, held-out evaluation, export
    "vae_step_s": 2.5,  # batch 8 (2.3-2.6 s where nothing else ran; 433 s for 120 steps with a neighbour)
    "unet_step_s": 2.25,  # batch 64
    "stage1_setup_s": 117.0,  # VAE latents of the pretraining frames
    "stage1_step_s": 2.3,  # batch 16, latents cached
    "stage2_setup_s": 225.0,  # frozen Student maps of the target frames
    "stage2_step_s": 0.4,  # batch 32, 4 noise draws
    "reference_setup_s": 11.0,
    "reference_step_s": 1.26,  # batch 32, ResNet-18-GN/2 on pixels
    "eval_episode_s": 5.0,  # per episode and worker, Robot-DIFT, 250-step cap
    "eval_reference_episode_s": 2.5,  # per episode, one worker beside Stage II
}


@dataclass(frozen=True)
class PlanStep:
    name: str
    what: str
    estimate_s: float  # idle reference machine, this step alone
    lane: str  # "main" | "A" | "B" (the two training lanes) | "end"
    done: bool = False


def _done_markers(cfg: QuickstartConfig, paths: dict) -> dict[str, bool]:
    return {
        "demos": _done(paths["pretrain_demos"]) and _done(paths["target_demos"]),
        "teacher": bool(cfg.sd_source) or _done(paths["teacher"] / "robot_dift_source.json"),
        "stage1": _lane_done(paths, "stage1"),
        "stage2": _lane_done(paths, "stage2"),
        "reference": _lane_done(paths, "reference"),
        "eval_reference": _done(paths["eval"] / "reference" / "results.json"),
        "eval_robot_dift": _done(paths["eval"] / "stage2" / "results.json"),
        "report": _done(Path(cfg.out) / RESULTS_FILE),
    }


def plan(cfg: QuickstartConfig) -> list[PlanStep]:
    """Every step with its step counts, its idle-machine estimate and whether its output is already there."""
    e = _EST
    done = _done_markers(cfg, _paths(cfg))
    demos = len(cfg.pretrain_tasks) * cfg.pretrain_episodes + len(cfg.target_tasks) * cfg.target_episodes
    evals = len(cfg.target_tasks) * cfg.eval_episodes
    budget = cfg.budget
    t = teacher_steps(cfg)
    if cfg.sd_source:
        teacher_what, teacher_s = f"use {cfg.sd_source}", 0.0
    elif budget:
        teacher_what, teacher_s = (
            f"tiny LDM (VAE + U-Net), {cfg.teacher_budget_s:g} s budget",
            cfg.teacher_budget_s,
        )
    else:
        teacher_what = f"tiny LDM: VAE {t['vae']} steps x batch {cfg.teacher_vae_batch}, U-Net {t['unet']} steps x batch 64"
        teacher_s = e["teacher_setup_s"] + t["vae"] * e["vae_step_s"] + t["unet"] * e["unet_step_s"]

    def lane(steps, batch, setup, per_step, budget_s):
        return setup + (budget_s if budget else steps * per_step)

    b = " (or the budget)" if budget else ""
    return [
        PlanStep(
            "demos",
            f"{len(cfg.pretrain_tasks)} pretraining tasks x {cfg.pretrain_episodes} + {len(cfg.target_tasks)} "
            f"target tasks x {cfg.target_episodes} demos at {cfg.image_size} px",
            demos * e["demo_episode_s"] / cfg.workers,
            "main",
            done["demos"],
        ),
        PlanStep("teacher", teacher_what, teacher_s, "A", done["teacher"]),
        PlanStep(
            "stage1",
            f"{cfg.stage1_steps} steps{b} x batch {cfg.stage1_batch}, lambda 0.1 -> 0.001",
            lane(
                cfg.stage1_steps,
                cfg.stage1_batch,
                e["stage1_setup_s"],
                e["stage1_step_s"],
                cfg.stage1_budget_s,
            ),
            "A",
            done["stage1"],
        ),
        PlanStep(
            "stage2",
            f"{cfg.stage2_steps} steps{b} x batch {cfg.stage2_batch}, Student frozen",
            lane(
                cfg.stage2_steps,
                cfg.stage2_batch,
                e["stage2_setup_s"],
                e["stage2_step_s"],
                cfg.stage2_budget_s,
            ),
            "A",
            done["stage2"],
        ),
        PlanStep(
            "reference",
            f"{cfg.stage2_steps} steps{b} x batch {cfg.stage2_batch}, ResNet-18-GN/{64 // cfg.reference_width} from "
            "scratch (beside lane A)",
            lane(
                cfg.stage2_steps,
                cfg.stage2_batch,
                e["reference_setup_s"],
                e["reference_step_s"],
                cfg.stage2_budget_s,
            ),
            "B",
            done["reference"],
        ),
        PlanStep(
            "eval_reference",
            f"reference on {len(cfg.target_tasks)} tasks x {cfg.eval_episodes} held-out layouts, 1 worker",
            evals * e["eval_reference_episode_s"],
            "B",
            done["eval_reference"],
        ),
        PlanStep(
            "eval_robot_dift",
            f"Robot-DIFT on {len(cfg.target_tasks)} tasks x {cfg.eval_episodes} held-out layouts, "
            f"{cfg.workers} workers",
            evals * e["eval_episode_s"] / cfg.workers,
            "end",
            done["eval_robot_dift"],
        ),
        PlanStep("report", "results.json, results.md, training_curves.png", 5.0, "end", done["report"]),
    ]


def plan_total_s(steps: list[PlanStep], remaining: bool = False) -> float:
    """The critical path: demos, then lane A (teacher -> Stage I -> Stage II) beside lane B (reference ->
    its evaluation, which starts after Stage I), then Robot-DIFT's evaluation and the report."""
    s = {p.name: (0.0 if remaining and p.done else p.estimate_s) for p in steps}
    stage1_end = s["teacher"] + s["stage1"]
    lane_a = stage1_end + s["stage2"]
    lane_b = max(stage1_end, s["reference"]) + s["eval_reference"]
    return s["demos"] + max(lane_a, lane_b) + s["eval_robot_dift"] + s["report"]


def format_plan(cfg: QuickstartConfig, steps: list[PlanStep] | None = None) -> str:
    steps = plan(cfg) if steps is None else steps
    mode = "wall-clock budgets (--budget)" if cfg.budget else "step counts"
    lines = [f"robot-dift quickstart -> {cfg.out}  (preset {cfg.preset}, {mode})"]
    for p in steps:
        lines.append(
            f"  {'[done]' if p.done else '[    ]'} {p.name:<16}{p.what:<88} ~{p.estimate_s / 60:5.1f} min"
        )
    total, left = plan_total_s(steps), plan_total_s(steps, remaining=True)
    lines.append(
        f"  {'':6} {'total':<16}{'(idle 2-core machine, critical path; longer under load)':<88} ~{total / 60:5.1f} min"
    )
    if any(p.done for p in steps):
        lines.append(f"  {'':6} {'remaining':<16}{'([done] steps are skipped)':<88} ~{left / 60:5.1f} min")
    return "\n".join(lines)


def _check_resume(cfg: QuickstartConfig) -> None:
    f = Path(cfg.out) / "quickstart_config.json"
    if not f.is_file():
        return
    old = {k: v for k, v in json.loads(f.read_text()).items() if k not in _RUN_ONLY_FIELDS}
    new = cfg.content()
    differ = sorted(k for k in set(old) & set(new) if old[k] != new[k])  # a field added since: not compared
    if differ:
        raise ValueError(
            f"{cfg.out} holds a quickstart run with other settings (differs in: "
            + ", ".join(f"{k}: {old.get(k)!r} -> {new.get(k)!r}" for k in differ)
            + "); use a new --out, or the original settings to resume it"
        )


def run_quickstart(cfg: QuickstartConfig, dry_run: bool = False) -> dict | None:
    print(format_plan(cfg), flush=True)
    if dry_run:
        return None
    _check_resume(cfg)
    paths = _paths(cfg)
    Path(cfg.out).mkdir(parents=True, exist_ok=True)
    write_json_atomic(Path(cfg.out) / "quickstart_config.json", asdict(cfg))
    wall_file = Path(cfg.out) / "wall_time_s.json"
    wall = json.loads(wall_file.read_text()) if wall_file.is_file() else {}
    t_total = time.perf_counter()

    def timed(name, fn, *args):
        t, cpu = time.perf_counter(), time.process_time()
        _log(f"{name} ...")
        result = fn(*args)
        wall[name] = wall.get(name, 0.0) + time.perf_counter() - t
        wall[f"{name}_cpu"] = wall.get(f"{name}_cpu", 0.0) + time.process_time() - cpu
        write_json_atomic(wall_file, wall)
        _log(f"{name} done in {time.perf_counter() - t:.0f} s")
        return result

    import torch

    torch.set_num_threads(1)  # every lane runs one thread: two lanes share the two cores without contention
    timed("demos", step_demos, cfg, paths)
    # lane A: teacher -> Stage I -> Stage II -> eval;  lane B: reference training -> reference eval
    jobs: list[_Job] = []
    try:
        reference = _Job("reference", _lane_cmd(cfg, paths, "reference"), paths, wall)
        jobs.append(reference)
        paths["teacher_folder"] = Path(timed("teacher", step_teacher, cfg, paths))
        teacher_check = step_teacher_check(cfg, paths)
        stage1 = _Job("stage1", _lane_cmd(cfg, paths, "stage1"), paths, wall)
        jobs.append(stage1)
        stage1.wait()
        stage2 = _Job("stage2", _lane_cmd(cfg, paths, "stage2"), paths, wall)
        jobs.append(stage2)
        reference.wait()
        names = policy_names(cfg)
        results = {names["reference"]: timed("eval_reference", step_eval, cfg, paths, "reference", 1)}
        stage2.wait()
    except BaseException:
        for job in jobs:  # a failed step (or Ctrl-C) leaves no lane running: their checkpoints resume
            if job.proc is not None and job.proc.poll() is None:
                job.proc.terminate()
        raise
    results[names["stage2"]] = timed("eval_robot_dift", step_eval, cfg, paths, "stage2", cfg.workers)
    wall["total"] = time.perf_counter() - t_total
    write_json_atomic(wall_file, wall)
    return step_report(
        cfg,
        paths,
        dict(sorted(results.items(), key=lambda kv: kv[0] != names["stage2"])),
        wall,
        teacher_check,
    )


def run(args: argparse.Namespace) -> int:
    cfg = QuickstartConfig(
        out=args.out,
        preset=args.preset,
        sd_source=args.sd_source,
        use_state=args.state,
        pretrain_episodes=args.pretrain_episodes,
        target_episodes=args.target_episodes,
        eval_episodes=args.eval_episodes,
        teacher_vae_steps=args.teacher_vae_steps,
        teacher_unet_steps=args.teacher_unet_steps,
        stage1_steps=args.stage1_steps,
        stage2_steps=args.stage2_steps,
        budget=args.budget,
        teacher_budget_s=args.teacher_budget,
        stage1_budget_s=args.stage1_budget,
        stage2_budget_s=args.stage2_budget,
        policy_lr=args.policy_lr,
        noise_samples=args.noise_samples,
        workers=args.workers,
        seed=args.seed,
        allow_weak_teacher=args.allow_weak_teacher,
        extra_data=tuple(args.data or ()),
        **({"target_tasks": tuple(args.target_tasks.split(","))} if args.target_tasks else {}),
        **({"pretrain_tasks": tuple(args.pretrain_tasks.split(","))} if args.pretrain_tasks else {}),
    )
    run_quickstart(cfg, dry_run=args.dry_run)
    return 0


def register_cli(subparsers) -> None:
    d = QuickstartConfig()
    p = subparsers.add_parser(
        "quickstart",
        help=__doc__.splitlines()[0],
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--out", default=d.out, help=f"run folder (default {d.out}); re-running resumes")
    p.add_argument(
        "--dry-run",
        action="store_true",
        help="print the plan (marking steps already done) and estimated time",
    )
    p.add_argument(
        "--preset", default="tiny", choices=["tiny", "paper"], help="tiny (CPU) or paper (needs --sd-source)"
    )
    p.add_argument(
        "--sd-source", help="SD2.1 hub id or local folder (paper preset; skips teacher pretraining)"
    )
    p.add_argument(
        "--data", action="append", help="extra pretraining data (robomimic HDF5 / LeRobot v3), e.g. DROID"
    )
    p.add_argument("--pretrain-tasks", help=f"comma-separated (default {','.join(PRETRAIN_TASKS)})")
    p.add_argument("--target-tasks", help=f"comma-separated (default {','.join(TARGET_TASKS)})")
    p.add_argument(
        "--pretrain-episodes", type=int, default=d.pretrain_episodes, help="demos per pretraining task"
    )
    p.add_argument("--target-episodes", type=int, default=d.target_episodes, help="demos per target task")
    p.add_argument(
        "--eval-episodes", type=int, default=d.eval_episodes, help="held-out layouts per target task"
    )
    p.add_argument(
        "--teacher-vae-steps",
        type=int,
        default=d.teacher_vae_steps,
        help=f"teacher VAE steps (default {d.teacher_vae_steps})",
    )
    p.add_argument(
        "--teacher-unet-steps",
        type=int,
        default=d.teacher_unet_steps,
        help=f"teacher U-Net steps (default {d.teacher_unet_steps})",
    )
    p.add_argument(
        "--stage1-steps", type=int, default=d.stage1_steps, help=f"Stage I steps (default {d.stage1_steps})"
    )
    p.add_argument(
        "--stage2-steps",
        type=int,
        default=d.stage2_steps,
        help=f"Stage II steps, also the reference policy's (default {d.stage2_steps})",
    )
    p.add_argument(
        "--budget",
        action="store_true",
        help="wall-clock budgets instead of step counts (--teacher-budget, --stage1-budget, --stage2-budget; "
        "the step counts become caps): the results then depend on the machine's load",
    )
    p.add_argument(
        "--teacher-budget", type=float, default=d.teacher_budget_s, help="with --budget: teacher seconds"
    )
    p.add_argument(
        "--stage1-budget", type=float, default=d.stage1_budget_s, help="with --budget: Stage I seconds"
    )
    p.add_argument(
        "--stage2-budget",
        type=float,
        default=d.stage2_budget_s,
        help="with --budget: Stage II seconds (the reference policy gets the same)",
    )
    p.add_argument(
        "--allow-weak-teacher",
        action="store_true",
        help="continue past a teacher that does not beat its trivial baselines (warned in results.json)",
    )
    p.add_argument(
        "--policy-lr",
        type=float,
        default=d.policy_lr,
        help=f"Stage II and reference learning rate (default {d.policy_lr:g}; Table S1: 1e-4)",
    )
    p.add_argument(
        "--noise-samples",
        type=int,
        default=d.noise_samples,
        help=f"noise draws per observation encoding, Stage II and reference (default {d.noise_samples})",
    )
    p.add_argument(
        "--state",
        action=argparse.BooleanOptionalAction,
        default=d.use_state,
        help="proprioception for both policies (default on; --no-state: images only, as the paper's preset)",
    )
    p.add_argument("--workers", type=int, default=d.workers, help="simulator worker processes")
    p.add_argument("--seed", type=int, default=d.seed)
    p.set_defaults(func=run)
