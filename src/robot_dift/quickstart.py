"""`robot-dift quickstart`: the whole method at CPU scale, end to end, one function per step.

    1. demos      scripted-expert MetaWorld demonstrations: a pretraining task set (the stand-in
                  for DROID) and a disjoint target set with a button and an insertion task
    2. teacher    the tiny latent diffusion teacher (VAE + text-conditioned U-Net) pretrained on
                  pretraining-set frames: the CPU stand-in for SD2.1
    3. stage1     Stage I on the pretraining set: Student + S2-FPN + readout + policy, with the
                  annealed alignment to the frozen Teacher (Eq. 4)
    4. stage2     Stage II on the target set with the Student frozen (its maps cached per frame),
                  and, in parallel with the same wall-clock budget, data and inputs, the reference:
                  the same diffusion policy with Diffusion Policy's ResNet-18-GN image encoder
                  trained from scratch
    5. eval       closed-loop evaluation of both on held-out layouts of the target set
    6. report     a per-task success table, results.json and training-curve PNG

Re-running the same command resumes: finished steps are skipped, training stages continue from
their checkpoints. `--dry-run` prints the plan and the estimated time.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from robot_dift.config import save_config
from robot_dift.io_utils import write_json_atomic
from robot_dift.train.config import TrainConfig

PRETRAIN_TASKS = ("drawer-open-v3", "button-press-v3", "door-open-v3", "window-open-v3")
TARGET_TASKS = ("button-press-topdown-v3", "peg-insert-side-v3")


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
    teacher_budget_s: float = 420.0  # includes rendering the random-layout frames and encoding latents
    teacher_random_frames: int = 600
    teacher_frame_stride: int = 2  # every 2nd demo frame: neighbouring frames are near-duplicates
    # Under a wall-clock budget small VAE batches win: 100 s of VAE training gave held-out MSE 0.032
    # (batch 32, 73 steps), 0.023 (16, 140) and 0.016 (8, 280) here; the mean frame scores 0.070.
    teacher_vae_batch: int = 8
    teacher_vae_fraction: float = 0.3  # share of the teacher's training time given to the VAE
    teacher_warmup_steps: int = 5
    stage1_steps: int = 150
    stage1_batch: int = 16
    stage1_budget_s: float = 240.0
    stage2_steps: int = 3000
    stage2_batch: int = 32
    stage2_budget_s: float = 540.0  # also the reference policy's budget (they train side by side)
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
    sd_source: str | None = None  # --preset paper: local SD2.1 folder (skips teacher pretraining)
    extra_data: tuple[str, ...] = field(default_factory=tuple)  # more pretraining data (e.g. DROID LeRobot)

    def __post_init__(self):
        self.pretrain_tasks, self.target_tasks = tuple(self.pretrain_tasks), tuple(self.target_tasks)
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
            "stage1_steps",
            "stage2_steps",
            "workers",
            "noise_samples",
        ):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}={getattr(self, name)} must be >= 1")
        if not self.policy_lr > 0:
            raise ValueError(f"policy_lr={self.policy_lr} must be > 0")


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
    inputs, step and time budget, optimiser and policy head (the fairness contract of the table).
    Stage I's config needs the teacher folder and Stage II's the Stage I export, so each is
    resolved when its lane starts."""
    from robot_dift.presets import resolve_train

    stage1 = name == "stage1"
    overrides = {
        "run.steps": cfg.stage1_steps if stage1 else cfg.stage2_steps,
        "optim.batch_size": cfg.stage1_batch if stage1 else cfg.stage2_batch,
        "run.time_budget_s": cfg.stage1_budget_s if stage1 else cfg.stage2_budget_s,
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


def step_teacher(cfg: QuickstartConfig, paths: dict) -> str:
    if cfg.sd_source:
        _log(f"teacher: using {cfg.sd_source} (no tiny-teacher pretraining)")
        return cfg.sd_source
    from robot_dift.teacher import pretrain_teacher

    if _done(paths["teacher"] / "robot_dift_source.json"):
        _log(f"teacher: {paths['teacher']} exists, skipped")
        return str(paths["teacher"])
    pretrain_teacher(
        [paths["pretrain_demos"], *cfg.extra_data],
        paths["teacher"],
        image_size=cfg.image_size,
        random_layout_frames=cfg.teacher_random_frames,
        time_budget_s=cfg.teacher_budget_s,
        seed=cfg.seed,
        vae_steps=100_000,
        unet_steps=100_000,
        vae_batch_size=cfg.teacher_vae_batch,
        vae_time_fraction=cfg.teacher_vae_fraction,
        warmup_steps=cfg.teacher_warmup_steps,
        frame_stride=cfg.teacher_frame_stride,
    )
    return str(paths["teacher"])


def _lane_cmd(cfg: QuickstartConfig, paths: dict, name: str) -> list[str]:
    return _train_cmd(train_config(cfg, paths, name), paths[name])


class _Job:
    """A training subprocess (one torch thread: two of them share the two cores without contention).

    A watcher thread notes when the process exits, so its wall time is its own even when the
    quickstart only waits for it later.
    """

    def __init__(self, name: str, cmd: list[str], paths: dict, wall: dict):
        import threading

        self.name, self.log, self.wall = name, paths[name].with_suffix(".log"), wall
        self.done = (paths[name] / ("backbone_ema" if name == "stage1" else "policy")).exists()
        self.t0 = self.t_end = time.perf_counter()
        self.proc = None if self.done else _run(cmd, self.log, 1)
        self._watcher = None
        if self.proc is not None:
            self._watcher = threading.Thread(target=self._watch, daemon=True)
            self._watcher.start()
        _log(f"{name}: {'exists, skipped' if self.done else f'started (log {self.log})'}")

    def _watch(self) -> None:
        self.proc.wait()
        self.t_end = time.perf_counter()

    def wait(self) -> None:
        if self.proc is not None:
            self._watcher.join()
            _wait(self.proc, self.log, self.name)
            seconds = self.t_end - self.t0
            self.wall[self.name] = self.wall.get(self.name, 0.0) + seconds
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
    rows = []
    for name, res in results.items():
        for task, t in res["tasks"].items():
            rows.append(
                {"policy": name, "task": task, "success": t["success_rate"], "episodes": t["episodes"]}
            )
    return rows


def step_report(cfg: QuickstartConfig, paths: dict, results: dict, wall: dict) -> dict:
    rows = _success_rows(results)
    summaries = {}
    for key in ("stage1", "stage2", "reference"):
        f = paths[key] / "train_summary.json"
        summaries[key] = json.loads(f.read_text()) if f.is_file() else None
    names = policy_names(cfg)
    report = {
        "rows": rows,
        "wall_time_s": wall,
        "inputs": {
            "cameras": list(cfg.cameras),
            "image_size": cfg.image_size,
            "proprioception": cfg.use_state,
        },
        "train": summaries,
        "config": asdict(cfg),
        "note": (
            "tiny preset: the teacher is the project's own small LDM pretrained on simulator frames, the CPU "
            "stand-in for SD2.1; success figures are what this run measured"
        ),
    }
    write_json_atomic(Path(cfg.out) / "results.json", report)
    _plot_curves(paths, names, Path(cfg.out) / "training_curves.png")
    lines = [
        f"inputs for both policies: cameras {', '.join(cfg.cameras)} at {cfg.image_size} px, proprioception "
        f"{'on' if cfg.use_state else 'off'}; {cfg.eval_episodes} held-out layouts per task",
        f"{'policy':<34}{'task':<28}{'success':>8}{'episodes':>10}",
    ]
    for r in rows:
        lines.append(f"{r['policy']:<34}{r['task']:<28}{r['success']:>8.2f}{r['episodes']:>10}")
    for name, res in results.items():
        lines.append(f"{name:<34}{'average':<28}{res['average']:>8.2f}")
    lines.append("wall time per step (s): " + ", ".join(f"{k} {v:.0f}" for k, v in wall.items()))
    table = "\n".join(lines)
    (Path(cfg.out) / "results.md").write_text(table + "\n")
    print(table, flush=True)
    return report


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

# Per-step costs measured on the 2-core reference machine (idle; docs/quickstart.md), for the dry-run estimate.
_EST = {
    "demo_episode_s": 1.6,  # per episode and worker, 64 px, two cameras
    "eval_episode_s": 5.7,  # per episode and worker, tiny Robot-DIFT policy, 250-step cap
    "stage1_cache_s": 60.0,  # VAE latents of the pretraining frames
    "stage2_cache_s": 170.0,  # frozen Student maps of the target frames
}


def plan(cfg: QuickstartConfig) -> list[tuple[str, str, float]]:
    """(step, what, estimated seconds on the critical path) - lane B (reference) runs beside lane A."""
    demos = len(cfg.pretrain_tasks) * cfg.pretrain_episodes + len(cfg.target_tasks) * cfg.target_episodes
    evals = len(cfg.target_tasks) * cfg.eval_episodes
    return [
        (
            "demos",
            f"{len(cfg.pretrain_tasks)} pretraining tasks x {cfg.pretrain_episodes} + {len(cfg.target_tasks)} "
            f"target tasks x {cfg.target_episodes} demos at {cfg.image_size} px, {cfg.workers} workers",
            demos * _EST["demo_episode_s"] / cfg.workers,
        ),
        (
            "teacher",
            "tiny LDM (VAE + U-Net) on pretraining frames" if not cfg.sd_source else f"use {cfg.sd_source}",
            0.0 if cfg.sd_source else cfg.teacher_budget_s,  # the budget includes its data steps
        ),
        (
            "stage1",
            f"<= {cfg.stage1_steps} steps x batch {cfg.stage1_batch}, lambda 0.1 -> 0.001",
            cfg.stage1_budget_s + _EST["stage1_cache_s"],
        ),
        (
            "stage2",
            f"<= {cfg.stage2_steps} steps x batch {cfg.stage2_batch}; beside it the reference "
            f"(same budget) and its evaluation",
            cfg.stage2_budget_s + _EST["stage2_cache_s"],
        ),
        (
            "eval",
            f"Robot-DIFT on {len(cfg.target_tasks)} tasks x {cfg.eval_episodes} held-out layouts, "
            f"{cfg.workers} workers",
            evals * _EST["eval_episode_s"] / cfg.workers,
        ),
    ]


def run_quickstart(cfg: QuickstartConfig, dry_run: bool = False) -> dict | None:
    steps = plan(cfg)
    total = sum(s for *_, s in steps)
    print(f"robot-dift quickstart -> {cfg.out}  (preset {cfg.preset})")
    for name, what, est in steps:
        print(f"  {name:<20}{what:<85} ~{est / 60:5.1f} min")
    print(f"  {'total':<20}{'':<85} ~{total / 60:5.1f} min", flush=True)
    if dry_run:
        return None
    paths = _paths(cfg)
    Path(cfg.out).mkdir(parents=True, exist_ok=True)
    write_json_atomic(Path(cfg.out) / "quickstart_config.json", asdict(cfg))
    wall_file = Path(cfg.out) / "wall_time_s.json"
    wall = json.loads(wall_file.read_text()) if wall_file.is_file() else {}
    t_total = time.perf_counter()

    def timed(name, fn, *args):
        t = time.perf_counter()
        _log(f"{name} ...")
        result = fn(*args)
        wall[name] = wall.get(name, 0.0) + time.perf_counter() - t
        write_json_atomic(wall_file, wall)
        _log(f"{name} done in {time.perf_counter() - t:.0f} s")
        return result

    import torch

    torch.set_num_threads(1)  # every lane runs one thread: two lanes share the two cores without contention
    timed("demos", step_demos, cfg, paths)
    # lane A: teacher -> Stage I -> Stage II -> eval;  lane B: reference training -> reference eval
    reference = _Job("reference", _lane_cmd(cfg, paths, "reference"), paths, wall)
    paths["teacher_folder"] = Path(timed("teacher", step_teacher, cfg, paths))
    stage1 = _Job("stage1", _lane_cmd(cfg, paths, "stage1"), paths, wall)
    stage1.wait()
    stage2 = _Job("stage2", _lane_cmd(cfg, paths, "stage2"), paths, wall)
    reference.wait()
    names = policy_names(cfg)
    results = {names["reference"]: timed("eval_reference", step_eval, cfg, paths, "reference", 1)}
    stage2.wait()
    results[names["stage2"]] = timed("eval_robot_dift", step_eval, cfg, paths, "stage2", cfg.workers)
    wall["total"] = time.perf_counter() - t_total
    write_json_atomic(wall_file, wall)
    return step_report(
        cfg, paths, dict(sorted(results.items(), key=lambda kv: kv[0] != names["stage2"])), wall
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
        stage2_budget_s=args.stage2_budget,
        stage1_budget_s=args.stage1_budget,
        stage1_steps=args.stage1_steps,
        stage2_steps=args.stage2_steps,
        teacher_budget_s=args.teacher_budget,
        policy_lr=args.policy_lr,
        noise_samples=args.noise_samples,
        workers=args.workers,
        seed=args.seed,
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
    p.add_argument("--dry-run", action="store_true", help="print the plan and estimated time, run nothing")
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
        "--teacher-budget", type=float, default=d.teacher_budget_s, help="teacher pretraining seconds"
    )
    p.add_argument(
        "--stage1-steps",
        type=int,
        default=d.stage1_steps,
        help="Stage I step cap (the budget may stop it first)",
    )
    p.add_argument(
        "--stage2-steps",
        type=int,
        default=d.stage2_steps,
        help="Stage II and reference step cap (the budget may stop them first)",
    )
    p.add_argument("--stage1-budget", type=float, default=d.stage1_budget_s, help="Stage I seconds")
    p.add_argument(
        "--stage2-budget",
        type=float,
        default=d.stage2_budget_s,
        help="Stage II seconds (the reference policy gets the same)",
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
