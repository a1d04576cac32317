"""Run one grid job in this process: `python -m robot_dift.grid.jobs JOB.json`.

The grid runner starts every job as its own process (one torch thread, its own log), handing it
the job's complete description - the resolved configs, not command-line strings. Each kind calls
the project's Python API: demonstrations, the CPU stand-ins, a training stage, an evaluation.
"""

from __future__ import annotations

import functools
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

from robot_dift.grid.vla_jobs import run_vla


def run_demos(params: dict[str, Any], out: Path) -> None:
    # lazy: one process per job, which loads only its own kind's stack
    from robot_dift.sim.demos import DemoConfig, format_summary, generate_demos

    summary = generate_demos(DemoConfig(**params), progress=False)
    print(format_summary(summary), flush=True)


def run_teacher(params: dict[str, Any], out: Path) -> None:
    # lazy: one process per job, which loads only its own kind's stack
    from robot_dift.teacher import pretrain_teacher

    pretrain_teacher(
        params["datasets"],
        out,
        image_size=params["image_size"],
        random_layout_frames=params["random_layout_frames"],
        time_budget_s=params["time_budget_s"],
        seed=params["seed"],
        # None: the time budget decides (the quickstart's recipe)
        vae_steps=params.get("vae_steps") or 100_000,
        unet_steps=params.get("unet_steps") or 100_000,
        vae_batch_size=8,
        vae_time_fraction=0.3,
        warmup_steps=5,
        frame_stride=2,
        progress=False,
    )


def run_dino(params: dict[str, Any], out: Path) -> None:
    cmd = [
        sys.executable,
        "-m",
        "robot_dift.cli",
        "pretrain-encoder",
        "--objective",
        "dino",
        "--out",
        str(out),
    ]
    for dataset in params["datasets"]:
        cmd += ["--data", dataset]
    cmd += ["--random-frames", str(params["random_layout_frames"])]
    if params.get("steps"):
        cmd += ["--steps", str(params["steps"])]
    if params["time_budget_s"]:
        cmd += ["--time-budget", str(params["time_budget_s"])]
    cmd += [
        "--size",
        str(params["image_size"]),
        "--seed",
        str(params["seed"]),
        "--threads",
        "1",
        "--no-progress",
    ]
    subprocess.run(cmd, check=True)


def run_latent(params: dict[str, Any], out: Path) -> None:
    # lazy: one process per job, which loads only its own kind's stack
    from robot_dift.latent.distill import LatentDistillConfig, distill_latent_encoder
    from robot_dift.train.runner import RunConfig, checkpoint_dirs

    run = RunConfig(
        out=str(out),
        steps=params.get("steps") or 100_000,  # None: the time budget decides
        seed=params["seed"],
        save_every=200,
        time_budget_s=params["time_budget_s"],
        tracker="none",
        num_threads=1,
    )
    config = LatentDistillConfig(
        sd_source=params["sd_source"],
        run=run,
        data=tuple(params["datasets"]),
        random_frames=params["random_frames"],
        image_size=params["image_size"],
    )
    report = distill_latent_encoder(config, resume=bool(checkpoint_dirs(out)), progress=False)
    print(json.dumps({k: report[k] for k in ("held_out", "map_cosine", "steps")}), flush=True)


def run_train(params: dict[str, Any], out: Path) -> None:
    # lazy: one process per job, which loads only its own kind's stack
    from robot_dift.presets import resolve_train
    from robot_dift.train.runner import checkpoint_dirs
    from robot_dift.train.stages import train

    config = resolve_train(
        params["stage"],
        params["preset"],
        data=tuple(params["data"]),
        out=str(out),
        encoder=params["encoder"],
        encoder_source=params["encoder_source"],
        encoder_fields=params["encoder_fields"],
        readout_kind=params["readout_kind"],
        fpn_maps=tuple(params["fpn_maps"]) if params.get("fpn_maps") else None,
        init_fpn_from_export=params.get("init_fpn_from_export", True),
        overrides=params["overrides"],
    )
    summary = train(config, resume=bool(checkpoint_dirs(out)), progress=False)
    print(json.dumps(summary), flush=True)


def run_eval(params: dict[str, Any], out: Path) -> None:
    # lazy: one process per job, which loads only its own kind's stack
    from robot_dift.eval.rollout import evaluate
    from robot_dift.policy import load_policy

    result = evaluate(
        functools.partial(load_policy, params["policy"]),
        [params["task"]],
        episodes=params["episodes"],
        seed=params["seed"],
        out_dir=out,
        workers=1,
        batch_episodes=params["batch_episodes"],
        max_steps=params["max_steps"],
        policy_name=params["policy_name"],
        progress=False,
    )
    task = result["tasks"][params["task"]]
    print(f"{params['policy_name']} {params['task']}: {task['successes']}/{task['episodes']}", flush=True)


RUNNERS = {
    "demos": run_demos,
    "teacher": run_teacher,
    "dino": run_dino,
    "latent": run_latent,
    "train": run_train,
    "eval": run_eval,
    "vla": run_vla,  # robot_dift.grid.vla_jobs
}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    job = json.loads(Path(argv[0]).read_text())
    import torch  # lazy: heavy dependency (torch)

    torch.set_num_threads(1)
    RUNNERS[job["kind"]](job["params"], Path(job["out"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
