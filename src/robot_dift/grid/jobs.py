"""Run one grid job in this process: `python -m robot_dift.grid.jobs JOB.json`, and what a job is.

The grid runner starts every job as its own process (one torch thread, its own log), handing it
the job's complete description: `params`, the fields of the same config class that the job's
command resolves (`KINDS[kind].config`), serialised by the plan and read back here. Each kind
calls the project's Python API with that config - never the command line:

    demos    sim.demos.DemoConfig                      generate_demos
    teacher  teacher.diffusion.TeacherConfig (+ datasets)   pretrain_teacher
    dino     teacher.encoder.EncoderPretrainConfig (+ datasets)   pretrain_encoder
    latent   latent.distill.LatentDistillConfig        distill_latent_encoder
    train    presets.TrainRecipe (+ export)            TrainRecipe.resolve -> train
    eval     EvalJob                                   eval.rollout.evaluate

A job's name hashes its parameters (`job_hash_material`): every field, so editing any of them names
another job. The grid's cells committed before the parameters were typed (2026-12-22) hashed fewer
fields; a field added since is left out of the hash while it holds the value every one of those jobs
ran with (`job_fields_v1.json`), so their names, and the committed cells, still hold.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from robot_dift.config import Config
from robot_dift.grid.vla_jobs import run_vla

V1_FIELDS_FILE = Path(__file__).with_name("job_fields_v1.json")


@dataclass(frozen=True)
class EvalJob(Config):
    """One cell's closed-loop evaluation: `policy` on `task`, the spec's [eval] settings."""

    policy: str
    task: str
    episodes: int
    seed: int
    max_steps: int
    batch_episodes: int
    policy_name: str


def _datasets_and(config_class: type) -> Callable[[dict[str, Any]], tuple[tuple[str, ...], Any]]:
    def read(params: dict[str, Any]) -> tuple[tuple[str, ...], Any]:
        rest = {k: v for k, v in params.items() if k != "datasets"}
        return tuple(params["datasets"]), config_class.from_dict(rest)

    return read


def run_demos(params: dict[str, Any], out: Path) -> None:
    # lazy: one process per job, which loads only its own kind's stack
    from robot_dift.sim.demos import DemoConfig, format_summary, generate_demos

    summary = generate_demos(DemoConfig(**params), progress=False)
    print(format_summary(summary), flush=True)


def run_teacher(params: dict[str, Any], out: Path) -> None:
    # lazy: one process per job, which loads only its own kind's stack
    from robot_dift.teacher import pretrain_teacher
    from robot_dift.teacher.diffusion import TeacherConfig

    datasets, config = _datasets_and(TeacherConfig)(params)
    pretrain_teacher(datasets, out, config, progress=False)


def run_dino(params: dict[str, Any], out: Path) -> None:
    # lazy: one process per job, which loads only its own kind's stack
    from robot_dift.teacher.encoder import (
        REPORT_FILE,
        EncoderPretrainConfig,
        format_encoder_report,
        pretrain_encoder,
    )

    datasets, config = _datasets_and(EncoderPretrainConfig)(params)
    pretrain_encoder(datasets, out, config, progress=False)
    print(format_encoder_report(json.loads((out / REPORT_FILE).read_text())), flush=True)


def run_latent(params: dict[str, Any], out: Path) -> None:
    # lazy: one process per job, which loads only its own kind's stack
    from robot_dift.latent.distill import LatentDistillConfig, distill_latent_encoder
    from robot_dift.train.runner import checkpoint_dirs

    config = LatentDistillConfig.from_dict(params)
    config = config.replace(run=config.run.replace(out=str(out)))
    report = distill_latent_encoder(config, resume=bool(checkpoint_dirs(out)), progress=False)
    print(json.dumps({k: report[k] for k in ("held_out", "map_cosine", "steps")}), flush=True)


def run_train(params: dict[str, Any], out: Path) -> None:
    # lazy: one process per job, which loads only its own kind's stack
    from robot_dift.presets import TrainRecipe
    from robot_dift.train.runner import checkpoint_dirs
    from robot_dift.train.stages import train

    recipe = TrainRecipe.from_dict({k: v for k, v in params.items() if k != "export"})
    summary = train(recipe.resolve(out), resume=bool(checkpoint_dirs(out)), progress=False)
    print(json.dumps(summary), flush=True)


def run_eval(params: dict[str, Any], out: Path) -> None:
    # lazy: one process per job, which loads only its own kind's stack
    from robot_dift.eval.rollout import evaluate
    from robot_dift.policy import load_policy

    job = EvalJob.from_dict(params)
    result = evaluate(
        functools.partial(load_policy, job.policy),
        [job.task],
        episodes=job.episodes,
        seed=job.seed,
        out_dir=out,
        workers=1,
        batch_episodes=job.batch_episodes,
        max_steps=job.max_steps,
        policy_name=job.policy_name,
        progress=False,
    )
    task = result["tasks"][job.task]
    print(f"{job.policy_name} {job.task}: {task['successes']}/{task['episodes']}", flush=True)


# -- names ------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class JobKind:
    """What the grid knows of one kind of job: how it runs, and which of its parameters name it.

    `hashed`: the parameters its name always hashed. `unhashed`: parameters that never enter the
    name (the output folder, which the name makes; the simulator workers of the demos). Every
    other parameter enters the name unless it holds its `job_fields_v1.json` value. A path into a
    nested config is dotted ("run.steps"); `legacy` renames a path to the key the hash always used.
    """

    run: Callable[[dict[str, Any], Path], None]
    hashed: tuple[str, ...] = ()
    unhashed: tuple[str, ...] = ()
    nested: tuple[str, ...] = ()
    legacy: dict[str, str] = dataclasses.field(default_factory=dict)


KINDS: dict[str, JobKind] = {
    "demos": JobKind(
        run_demos, hashed=("tasks", "episodes", "image_size", "cameras", "seed"), unhashed=("out", "workers")
    ),
    "teacher": JobKind(
        run_teacher,
        hashed=(
            "datasets",
            "image_size",
            "random_layout_frames",
            "time_budget_s",
            "vae_steps",
            "unet_steps",
            "seed",
        ),
    ),  # fmt: skip
    "dino": JobKind(
        run_dino, hashed=("datasets", "image_size", "random_layout_frames", "time_budget_s", "steps", "seed")
    ),
    "latent": JobKind(
        run_latent,
        hashed=(
            "sd_source",
            "data",
            "image_size",
            "random_frames",
            "run.time_budget_s",
            "run.steps",
            "run.seed",
        ),
        unhashed=("run.out",),
        nested=("run",),
        legacy={
            "data": "datasets",
            "run.time_budget_s": "time_budget_s",
            "run.steps": "steps",
            "run.seed": "seed",
        },
    ),  # fmt: skip
    "train": JobKind(
        run_train,
        hashed=(
            "stage",
            "preset",
            "data",
            "encoder",
            "encoder_source",
            "encoder_fields",
            "readout_kind",
            "fpn_maps",
            "overrides",
            "export",
        ),
    ),  # fmt: skip
    "eval": JobKind(run_eval),  # named by its training job and task, not by a hash
    "vla": JobKind(run_vla),  # robot_dift.grid.vla_jobs
}
RUNNERS: dict[str, Callable[[dict[str, Any], Path], None]] = {k: kind.run for k, kind in KINDS.items()}

# values spelled anew since the committed names were made: the hash keeps the spelling they hashed
# (kind, path into the material) -> {value now: value then}
_V1_SPELLINGS: dict[tuple[str, tuple[str, ...]], dict[Any, Any]] = {
    ("train", ("overrides", "distill.lambda_mode")): {"no-align": "none"},  # Stage I without alignment
    ("teacher", ("vae_steps",)): {100_000: None},  # None was "the time budget decides"
    ("teacher", ("unet_steps",)): {100_000: None},
}


@functools.cache
def v1_fields() -> dict[str, dict[str, Any]]:
    return json.loads(V1_FIELDS_FILE.read_text())


def _flat(params: dict[str, Any], nested: tuple[str, ...]) -> dict[str, Any]:
    out = {}
    for key, value in params.items():
        if key in nested:
            out.update({f"{key}.{k}": v for k, v in value.items()})
        else:
            out[key] = value
    return out


def job_hash_material(kind: str, params: dict[str, Any]) -> dict[str, Any]:
    """What a job's name hashes: its parameters, less those it never hashed and those added since the
    committed cells that still hold the value those cells ran with."""
    spec = KINDS[kind]
    before = v1_fields().get(kind, {})
    flat = _flat(json.loads(json.dumps(params, default=str)), spec.nested)  # plain JSON values
    material = {}
    for path, value in flat.items():
        if path in spec.unhashed or (path not in spec.hashed and path in before and before[path] == value):
            continue
        material[spec.legacy.get(path, path)] = value
    for (k, path), spelling in _V1_SPELLINGS.items():
        if k == kind:
            material = _respelled(material, path, spelling)
    return material


def _respelled(material: dict[str, Any], path: tuple[str, ...], spelling: dict[Any, Any]) -> dict[str, Any]:
    head, rest = path[0], path[1:]
    if head not in material:
        return material
    value = material[head]
    if rest:
        return {**material, head: _respelled(value, rest, spelling)} if isinstance(value, dict) else material
    try:
        return {**material, head: spelling[value]} if value in spelling else material
    except TypeError:  # an unhashable value: spelled as it is
        return material


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    job = json.loads(Path(argv[0]).read_text())
    import torch  # lazy: heavy dependency (torch)

    torch.set_num_threads(1)
    RUNNERS[job["kind"]](job["params"], Path(job["out"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
