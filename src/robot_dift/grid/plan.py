"""A grid spec -> the jobs that make its cells, each built once however many arms need it.

Jobs, in dependency order (each writes one folder under the grid's root):

    demos/{pretrain,target}-<h>        scripted-expert demonstrations (the same for every arm)
    standins/teacher-<h>               the tiny latent diffusion teacher (CPU stand-in for SD2.1)
    standins/dino-<h>                  the DINO stand-in (CPU stand-in for DINOv2)
    stage1/<encoder>-<mode>-<h>/seed<k>  one Stage I per (encoder, alignment mode, seed), shared by arms
    train/<arm>-<h>/seed<k>            Stage II (frozen encoder) or direct fine-tuning: one policy per
                                       (arm, seed) over all target tasks
    eval/<arm>-<h>/seed<k>/<task>      closed-loop evaluation: a cell (arm, task, seed)

<h> is a short hash of everything the job's output depends on (its parameters and, through them,
its inputs), so specs sharing one root share exactly the jobs that are the same, and never a job
that only has the same name.

Every job's parameters are the config its command resolves (`grid.jobs.KINDS`): a training job
carries a `TrainRecipe` (resolved into its `TrainConfig` when it runs, once the export it starts from
exists), a stand-in its `TeacherConfig` / `EncoderPretrainConfig` / `LatentDistillConfig`; every arm trains on the same demonstrations, inputs and budget and is evaluated on the
same held-out layouts (`eval.seed`), so a difference between arms comes from the arm. A job is
done when its output is complete (`Job.done`), so a re-run recomputes nothing and deleting one
cell's folder recomputes only that cell (and the training it needs, if its checkpoint is gone). A
job that only finished cells need is not run: with the cells' records kept (`grid.archive`), a root
may lose every checkpoint and still resume.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from robot_dift.backbone.latents import LATENT_ENCODER_DIR
from robot_dift.encoders import get_spec
from robot_dift.grid.jobs import EvalJob, job_hash_material
from robot_dift.grid.spec import Arm, GridSpec
from robot_dift.grid.vla_jobs import VLA_KIND, vla_estimate_s, vla_job_params
from robot_dift.latent.distill import LatentDistillConfig
from robot_dift.precision import resolve_precision
from robot_dift.presets import TrainRecipe
from robot_dift.sim.demos import DemoConfig
from robot_dift.teacher.diffusion import UNET_PREFERS, VAE_PREFERS, TeacherConfig
from robot_dift.teacher.dino import DinoConfig
from robot_dift.teacher.encoder import EncoderPretrainConfig
from robot_dift.train.config import DataConfig
from robot_dift.train.runner import RunConfig

# noise draws cached per frame (stochastic encoders)
_NOISE_DRAWS = {f.name: f.default for f in fields(DataConfig)}["noise_draws"]

# Time estimates (`--dry-run`), per lane (one core), measured in the CPU pilot
# (docs/measured/grid/pilot.md) at 64 px, two cameras, machine load about 4 on 2 cores:
_EST_DEMO_S = 2.7  # per demo episode (64 px, two cameras, 2 workers): the pilot's 200 in 533 s
_EST_EPISODE_S = 3.0  # per evaluation episode at batch 8 (frozen encoder; x ensemble for DIFT)
_EST_FRAMES_PER_EPISODE = 120  # MetaWorld expert demonstrations, frames per episode
_EST_PASSES_PER_S = 50.0  # frozen encoder forward passes per second while building a cache
_EST_STEP_S = {"frozen": 0.7, "train": 3.8}  # Stage II step (batch 32): cached maps | encoder trained
# stand-ins, seconds per step on one idle lane (2026-12-21, their 420 s budgets' logs)
_EST_STANDIN_STEP_S = {
    "teacher.vae_steps": 0.93,  # 125 steps in 116 s
    "teacher.unet_steps": 3.2,  # 67 in 218 s
    "dino.steps": 0.55,  # 578 in 314 s
    "latent.steps": 2.3,  # 264 in 600 s under load (2026-12-16)
}
_EST_STANDIN_SETUP_S = 60.0  # frames, evaluation, export
# How those costs grow with the image side, as (side / 64) ** exponent: fitted to the same jobs at 64 and
# 96 px (2026-12-25, AMD EPYC AVX2, beside one other lane; docs/measured/grid/regime-pilot/README.md):
# the convolutional parts (teacher VAE x2.0, U-Net x2.2, ResNet-18-GN trained in Stage II x1.98 per step)
# nearly follow the pixel count (x2.25), the tiny DINO ViT less (x1.3), and a Stage II step on cached maps
# (x1.0) and an evaluation episode (x1.1, the simulator's share) barely move.
_EST_SIDE_EXPONENT = {"conv": 1.7, "vit": 0.65, "cached": 0.0, "sim": 0.25}


def _side_scale(image_size: int, part: str) -> float:
    """The factor by which a cost measured at 64 px grows at `image_size` px (`_EST_SIDE_EXPONENT`)."""
    return (image_size / 64) ** _EST_SIDE_EXPONENT[part]


# the stand-ins' recipe at grid scale, beside the spec's [standins] fields: fields of each job's config,
# so of its name (a step count left to the time budget is a cap that the budget stops first)
TEACHER_RECIPE = {"vae_batch_size": 8, "vae_time_fraction": 0.3, "warmup_steps": 5, "frame_stride": 2}
LATENT_RUN = {"save_every": 200, "tracker": "none", "num_threads": 1}
UNCAPPED_STEPS = 100_000  # the step count of a stand-in that its time budget decides


@dataclass
class Job:
    name: str  # unique, also its folder under the root
    kind: str  # demos | teacher | dino | latent | train | eval
    params: dict[str, Any]
    deps: tuple[str, ...] = ()
    lanes: int = 1  # cores it occupies
    estimate_s: float = 0.0
    cells: tuple[tuple[str, str, int], ...] = field(default_factory=tuple)  # (arm, task, seed) it produces

    def out(self, root: Path) -> Path:
        return root / self.name

    def weights(self, root: Path) -> Path | None:
        """The folder of weights this job leaves for the jobs that need it (None: records, not weights)."""
        if self.kind in ("teacher", "dino"):
            return self.out(root)  # the export alone: their work folders are `<out>.partial/`
        if self.kind == "latent":  # trains in its out folder (checkpoints, VAE targets): the export only
            return self.out(root) / LATENT_ENCODER_DIR
        if self.kind == "train":
            return self.out(root) / ("backbone_ema" if self.params["export"] == "backbone" else "policy")
        if self.kind == VLA_KIND:
            return self.out(root) / "policy"
        return None

    def done(self, root: Path) -> bool:
        out = self.out(root)
        if self.kind == "demos":
            return Path(self.params["out"]).is_file()  # written last, atomically
        if self.kind == "teacher":
            return (out / "robot_dift_source.json").is_file()
        if self.kind == "dino":
            return (out / "encoder.json").is_file()
        if self.kind == "latent":
            return (out / "distill_report.json").is_file()  # written after the encoder's export
        if self.kind == "train":
            return (out / ("backbone_ema" if self.params["export"] == "backbone" else "policy")).is_dir()
        if self.kind == VLA_KIND:
            return (out / "policy" / "vla_config.json").is_file()
        if self.kind == "eval":
            results = out / "results.json"
            if not results.is_file():
                return False
            data = json.loads(results.read_text())
            return bool(data.get("complete")) and data.get("episodes_found") == self.params["episodes"]
        raise ValueError(f"unknown job kind {self.kind!r}")


def _relative_to(obj: Any, prefix: str) -> Any:
    if isinstance(obj, str):
        return "<root>/" + obj.removeprefix(prefix) if obj.startswith(prefix) else obj
    if isinstance(obj, dict):
        return {k: _relative_to(v, prefix) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_relative_to(v, prefix) for v in obj]
    return obj


def _standin_estimate(
    kind: str, steps: dict[str, int | None], budget_s: float | None, image_size: int = 64
) -> float:
    """Seconds a stand-in trains: its step count at the measured speed (scaled to `image_size`), or its
    cap if that comes first."""
    if any(v is None for v in steps.values()):
        return float(budget_s)  # the time budget decides
    scale = _side_scale(image_size, "vit" if kind == "dino" else "conv")
    est = sum(n * _EST_STANDIN_STEP_S[f"{kind}.{k}"] for k, n in steps.items()) * scale + _EST_STANDIN_SETUP_S
    return min(est, budget_s) if budget_s else est


def _hash(obj: Any) -> str:
    return hashlib.blake2b(json.dumps(obj, sort_keys=True, default=str).encode(), digest_size=4).hexdigest()


def stage1_key(arm: Arm) -> str:
    """Arms with the same encoder, encoder options and alignment mode share their Stage I."""
    opts = f"-{_hash(arm.encoder_options)}" if arm.encoder_options else ""
    return f"{arm.encoder}-{arm.stage1}{opts}"


class _PlanViews:
    """What a runner and `--dry-run` read off a plan: its `jobs` under its `root`."""

    root: Path
    jobs: dict[str, Job]

    def pending(self, assume_done: frozenset[str] = frozenset()) -> list[Job]:
        """The jobs still to run: every unfinished cell and the unfinished jobs it needs. A job only
        finished cells need is not run (a Stage II whose checkpoints were deleted, or never made in
        this root because its cells came from an archive); `assume_done` names jobs to count as done."""
        done = {name for name, job in self.jobs.items() if name in assume_done or job.done(self.root)}
        stack = [name for name, job in self.jobs.items() if job.cells and name not in done]
        needed = set(stack)
        while stack:
            for dep in self.jobs[stack.pop()].deps:
                if dep not in done and dep not in needed:
                    needed.add(dep)
                    stack.append(dep)
        return [job for name, job in self.jobs.items() if name in needed]

    def estimate(self, lanes: int, assume_done: frozenset[str] = frozenset()) -> dict[str, float]:
        todo = self.pending(assume_done)
        lane_s = sum(j.estimate_s * j.lanes for j in todo)
        return {"jobs": len(todo), "lane_seconds": lane_s, "wall_seconds_estimate": lane_s / max(1, lanes)}


class GridPlan(_PlanViews):
    """The jobs of a spec, rooted at `root`."""

    def __init__(self, spec: GridSpec, root: str | Path):
        self.spec, self.root = spec, Path(root)
        self.jobs: dict[str, Job] = {}
        self._build()

    # -- paths ------------------------------------------------------------------------------------
    def path(self, name: str) -> Path:
        return self.root / name

    def _hash(self, params: dict[str, Any]) -> str:
        """A job's name hash: its parameters with paths inside the root written relative to it, so a
        job has one name under any --out (an archive of cells restores into any root)."""
        return _hash(_relative_to(params, f"{self.root}/"))

    def _name_hash(self, kind: str, params: dict[str, Any], **tweaks: Any) -> str:
        """The hash of a job's parameters as `grid.jobs.job_hash_material` selects them (`tweaks`:
        keys of that material replaced, e.g. a seed that the job's folder names instead)."""
        return self._hash(job_hash_material(kind, params) | tweaks)

    def demos_job(self, split: str) -> tuple[str, ...]:
        """The job that makes a split's demonstrations (none for a dataset the spec names)."""
        name = self._demo_names[split]
        return (name,) if name else ()

    def target_demos(self, arm: Arm) -> tuple[Path, tuple[str, ...]]:
        """(the target demonstrations `arm` trains on, the job that makes them). An encoder whose state
        takes observation keys (`state_obs`: oracle-state's object poses) gets the same episodes recorded
        with them (`DemoConfig.extra_obs`), a demos job of its own name; a dataset the spec names must
        hold them itself (training says so if it does not)."""
        extra = get_spec(arm.encoder).state_obs
        if extra and not self.spec.data.use_state:
            raise ValueError(
                f"arm {arm.name!r}: encoder {arm.encoder!r} reaches the policy through its state "
                f"({', '.join(extra)} after the proprioception); set [data] use_state = true"
            )
        if not extra or "target" not in self._demo_configs:
            return self.demos["target"], self.demos_job("target")
        config = dataclasses.replace(self._demo_configs["target"], extra_obs=tuple(extra))
        name = f"demos/target-{self._name_hash('demos', dataclasses.asdict(config))}"
        out = self.path(name) / "demos.hdf5"
        params = dataclasses.asdict(dataclasses.replace(config, out=str(out)))
        est = len(config.tasks) * config.episodes * _EST_DEMO_S
        self._add(Job(name, "demos", params, lanes=2, estimate_s=est))
        return out, (name,)

    def _add(self, job: Job) -> Job:
        self.jobs.setdefault(job.name, job)
        return self.jobs[job.name]

    # -- the graph --------------------------------------------------------------------------------
    @staticmethod
    def _needs_latent(arm: Arm) -> bool:
        """An arm on the fast latent encoder without a folder of its own: the grid distils one."""
        opts = arm.encoder_options
        return opts.get("latent_encoder") == "tiny" and opts.get("latent_encoder_source") is None

    def _build(self) -> None:
        spec = self.spec
        d = spec.data
        needs_latent = any(self._needs_latent(a) for a in spec.arms)
        needs_sd = needs_latent or any(get_spec(a.encoder).needs_sd_source for a in spec.arms)
        needs_dino = any(get_spec(a.encoder).needs_dino_source for a in spec.arms)
        needs_pretrain = (
            needs_sd and spec.standins.sd_source is None or needs_dino and spec.standins.dino_source is None
        )
        needs_pretrain = needs_pretrain or any(
            a.stage1 != "none" and a.training == "stage2" for a in spec.arms
        )
        self._demo_names: dict[str, str] = {}
        self._demo_configs: dict[str, DemoConfig] = {}
        self.demos: dict[str, Path] = {}
        for split, tasks, n, seed in (
            ("target", spec.target_tasks, d.target_episodes, 1),
            ("pretrain", spec.tasks.pretrain, d.pretrain_episodes, 0),
        ):
            given = d.pretrain_dataset if split == "pretrain" else d.target_dataset
            if given is not None:  # a dataset the user has: no job, nothing to wait for
                self._demo_names[split], self.demos[split] = None, Path(given)
                continue
            if split == "pretrain" and not (needs_pretrain and tasks):
                continue
            config = DemoConfig(
                tasks=tuple(tasks), episodes=n, out="demos.hdf5", image_size=d.image_size, cameras=tuple(d.cameras),
                seed=seed, workers=2,
            )  # fmt: skip
            name = f"demos/{split}-{self._name_hash('demos', dataclasses.asdict(config))}"
            self._demo_names[split], self._demo_configs[split] = name, config
            self.demos[split] = self.path(name) / "demos.hdf5"
            params = dataclasses.asdict(dataclasses.replace(config, out=str(self.demos[split])))
            self._add(Job(name, "demos", params, lanes=2, estimate_s=len(tasks) * n * _EST_DEMO_S))
        self._standins: dict[str, str] = {}
        for kind, needed, budget in (
            ("teacher", needs_sd and spec.standins.sd_source is None, spec.standins.teacher_budget_s),
            ("dino", needs_dino and spec.standins.dino_source is None, spec.standins.dino_budget_s),
        ):
            if not needed:
                continue
            if "pretrain" not in self.demos:
                raise ValueError(f"the {kind} stand-in trains on the pretraining demos: give tasks.pretrain")
            st = spec.standins
            steps = (
                {"vae_steps": st.teacher_vae_steps, "unet_steps": st.teacher_unet_steps}
                if kind == "teacher"
                else {"steps": st.dino_steps}
            )
            params = {"datasets": [str(self.demos["pretrain"])], **self._standin_config(kind, steps, budget)}
            name = f"standins/{kind}-{self._name_hash(kind, params)}"
            self._standins[kind] = name
            est = _standin_estimate(kind, steps, budget, d.image_size)
            self._add(Job(name, kind, params, deps=self.demos_job("pretrain"), estimate_s=est))
        if needs_latent and spec.standins.latent_source is None:
            sd, sd_deps = self.sd_source()
            run = RunConfig(
                out="",  # the job's folder (not hashed: the name makes it)
                steps=spec.standins.latent_steps or UNCAPPED_STEPS,
                seed=0,
                time_budget_s=spec.standins.latent_budget_s,
                **LATENT_RUN,
            )
            config = LatentDistillConfig(
                sd_source=sd,
                run=run,
                data=(str(self.demos["pretrain"]),),
                random_frames=spec.standins.random_frames,
                image_size=d.image_size,
            )
            name = f"standins/latent-{self._name_hash('latent', config.to_dict())}"
            params = config.replace(run=run.replace(out=str(self.path(name)))).to_dict()
            self._standins["latent"] = name
            deps = (*self.demos_job("pretrain"), *sd_deps)
            est = _standin_estimate(
                "latent", {"steps": spec.standins.latent_steps}, spec.standins.latent_budget_s, d.image_size
            )
            self._add(Job(name, "latent", params, deps=deps, estimate_s=est))
        for seed in spec.seeds:  # seed-major: a complete seed lands before the next starts
            for arm in spec.arms:
                self._arm_jobs(arm, seed)

    def _standin_config(
        self, kind: str, steps: dict[str, int | None], budget: float | None
    ) -> dict[str, Any]:
        """The teacher's `TeacherConfig` / the DINO stand-in's `EncoderPretrainConfig`, as a dict."""
        d, st = self.spec.data, self.spec.standins
        common = {
            "image_size": d.image_size,
            "random_layout_frames": st.random_frames,
            "time_budget_s": budget,
        }
        uncapped = {k: UNCAPPED_STEPS if v is None else v for k, v in steps.items()}
        if kind == "teacher":
            config = TeacherConfig(**common, **uncapped, seed=0, **TEACHER_RECIPE, **self.teacher_precision())
            return config.to_dict()
        crops = DinoConfig().crops.replace(global_size=d.image_size)  # as `robot-dift pretrain-encoder`
        config = EncoderPretrainConfig(
            objective="dino", **common, **steps, seed=0, dino=DinoConfig(crops=crops)
        )
        return config.to_dict()

    def teacher_precision(self) -> dict[str, str]:
        """The teacher stand-in's VAE and U-Net precisions, "auto" pinned for this machine's CPU (the
        stand-ins train on a CPU): the pinned value is a parameter of the teacher job, so it names it."""
        st = self.spec.standins
        return {
            "vae_precision": resolve_precision(st.teacher_vae_precision, "cpu", VAE_PREFERS).resolved,
            "unet_precision": resolve_precision(st.teacher_unet_precision, "cpu", UNET_PREFERS).resolved,
        }

    def sd_source(self) -> tuple[str, tuple[str, ...]]:
        if self.spec.standins.sd_source is not None:
            return self.spec.standins.sd_source, ()
        name = self._standins["teacher"]
        return str(self.path(name)), (name,)

    def dino_source(self) -> tuple[str, tuple[str, ...]]:
        if self.spec.standins.dino_source is not None:
            return self.spec.standins.dino_source, ()
        name = self._standins["dino"]
        return str(self.path(name)), (name,)

    def latent_source(self) -> tuple[str, tuple[str, ...]]:
        if self.spec.standins.latent_source is not None:
            return self.spec.standins.latent_source, ()
        name = self._standins["latent"]
        return str(self.path(name) / "latent_encoder"), (name,)

    def _encoder_source(self, arm: Arm) -> tuple[str | None, tuple[str, ...]]:
        spec = get_spec(arm.encoder)
        if spec.needs_sd_source:
            source, deps = self.sd_source()
            if self._needs_latent(arm):
                deps = (*deps, *self.latent_source()[1])
            return source, deps
        if spec.needs_dino_source:
            return self.dino_source()
        return None, ()  # random init (from scratch) or the preset's hub weights

    def _common_overrides(self, stage1: bool) -> dict[str, Any]:
        b, d = self.spec.budgets, self.spec.data
        return {
            "run.steps": b.stage1_steps if stage1 else b.stage2_steps,
            "optim.batch_size": b.stage1_batch if stage1 else b.stage2_batch,
            "run.time_budget_s": b.stage1_budget_s if stage1 else b.stage2_budget_s,
            "run.num_threads": 1,
            "run.log_every": 10,
            "run.save_every": 250,
            "run.tracker": "none",
            "data.cameras": d.cameras,
            "data.cache_dir": str(self.path("cache")),  # content-keyed: jobs with one frozen encoder share it
            "policy.image_size": d.image_size,
            "policy.use_state": d.use_state,
            "policy.head.num_inference_steps": b.ddim_steps,
            **(
                {}
                if stage1
                else {"optim.lr": b.policy_lr, "policy.head.noise_samples_per_obs": b.noise_samples}
            ),
        }

    def _encoder_fields(self, arm: Arm) -> dict[str, Any]:
        fields = dict(arm.encoder_options)
        if self._needs_latent(arm):
            fields["latent_encoder_source"] = self.latent_source()[0]
        if get_spec(arm.encoder).input_follows_frames:
            fields.setdefault("input_size", self.spec.data.image_size)
        return fields

    def _stage1_job(
        self, arm: Arm, seed: int, data: Path, name: str, deps: tuple[str, ...], finetune: bool
    ) -> Job:
        source, src_deps = self._encoder_source(arm)
        overrides = self._common_overrides(stage1=not finetune)
        overrides["run.seed"] = seed
        overrides["distill.lambda_mode"] = arm.stage1  # anneal | constant | no-align
        b = self.spec.budgets
        if finetune:  # the Stage I recipe on the target data, its own step count (default Stage II's)
            overrides["run.steps"] = b.finetune_steps or b.stage2_steps
            overrides["run.time_budget_s"] = b.finetune_budget_s
            overrides["optim.lr"] = b.policy_lr
            overrides["policy.head.noise_samples_per_obs"] = b.noise_samples
        recipe = TrainRecipe(
            stage="stage1",
            preset=self.spec.preset,
            data=(str(data),),
            encoder=arm.encoder,
            encoder_source=source,
            encoder_fields=self._encoder_fields(arm),
            readout_kind=arm.readout if finetune else "s2fpn",
            fpn_maps=arm.maps if (finetune and arm.maps) else None,
            overrides=overrides,
        )
        params = {**recipe.to_dict(), "export": "policy" if finetune else "backbone"}
        steps = overrides["run.steps"]
        side = _side_scale(self.spec.data.image_size, "conv")
        est = (overrides["run.time_budget_s"] or steps * 2.0 * side) + 80.0
        head, _, seed_part = name.rpartition("/")
        name = f"{head}-{self._name_hash('train', params, seed=None)}/{seed_part}"
        return self._add(Job(name, "train", params, deps=(*deps, *src_deps), estimate_s=est))

    def _passes(self, arm: Arm, draws: int) -> int:
        """Encoder forward passes per image: cached noise draws x ensemble size (a stochastic encoder)."""
        ensemble = int(arm.encoder_options.get("ensemble_size", 1))
        return draws * ensemble if get_spec(arm.encoder).stochastic or ensemble > 1 else 1

    def _cache_estimate(self, arm: Arm) -> float:
        spec = self.spec
        images = (
            len(spec.target_tasks)
            * spec.data.target_episodes
            * _EST_FRAMES_PER_EPISODE
            * len(spec.data.cameras)
        )
        side = _side_scale(spec.data.image_size, "conv")
        return images * self._passes(arm, draws=_NOISE_DRAWS) / _EST_PASSES_PER_S * side

    def _arm_jobs(self, arm: Arm, seed: int) -> None:
        spec = self.spec
        target_data, target = self.target_demos(arm)
        if arm.training == "finetune":
            train = self._stage1_job(arm, seed, target_data, f"train/{arm.name}/seed{seed}", target, True)
        elif arm.training == VLA_KIND:  # robot_dift.grid.vla_jobs
            source, src_deps = self._encoder_source(arm)
            if arm.stage1 != "none":
                s1 = self._stage1_job(
                    arm, seed, self.demos["pretrain"], f"stage1/{stage1_key(arm)}/seed{seed}",
                    self.demos_job("pretrain"), False,
                )  # fmt: skip
                source, src_deps = str(self.path(s1.name) / "backbone_ema"), (s1.name,)
            params = vla_job_params(self, arm, seed, source)
            key = params | {"overrides": {**params["overrides"], "run.seed": None}}
            name = f"train/{arm.name}-{self._hash(key)}/seed{seed}"
            deps = (*target, *src_deps)
            train = self._add(Job(name, VLA_KIND, params, deps=deps, estimate_s=vla_estimate_s(self)))
        else:
            deps: tuple[str, ...] = target
            source, src_deps = self._encoder_source(arm)
            init_fpn = False
            if arm.stage1 != "none":
                s1 = self._stage1_job(
                    arm,
                    seed,
                    self.demos["pretrain"],
                    f"stage1/{stage1_key(arm)}/seed{seed}",
                    self.demos_job("pretrain"),
                    False,
                )
                source, src_deps = str(self.path(s1.name) / "backbone_ema"), (s1.name,)
                init_fpn = arm.readout == "s2fpn" and arm.maps is None  # continue Stage I's S2-FPN as built
            overrides = {**self._common_overrides(stage1=False), "run.seed": seed}
            recipe = TrainRecipe(
                stage="stage2",
                preset=spec.preset,
                data=(str(target_data),),
                encoder=arm.encoder,
                encoder_source=source,
                encoder_fields={} if arm.stage1 != "none" else self._encoder_fields(arm),
                readout_kind=arm.readout,
                fpn_maps=arm.maps,
                init_fpn_from_export=init_fpn,
                overrides=overrides,
            )
            params = {**recipe.to_dict(), "export": "policy"}
            stage2 = get_spec(arm.encoder).stage2
            side = _side_scale(spec.data.image_size, "cached" if stage2 == "frozen" else "conv")
            est = spec.budgets.stage2_budget_s or spec.budgets.stage2_steps * _EST_STEP_S[stage2] * side
            if stage2 == "frozen" and (arm.stage1 != "none" or seed == spec.seeds[0]):
                est += self._cache_estimate(arm)  # a source-frozen encoder's cache is shared by its seeds
            material = job_hash_material("train", params)
            unseeded = {**material["overrides"], "run.seed": None}  # the folder names the seed
            name = f"train/{arm.name}-{self._hash(material | {'overrides': unseeded})}/seed{seed}"
            train = self._add(Job(name, "train", params, deps=(*deps, *src_deps), estimate_s=est))
        sim = _side_scale(spec.data.image_size, "sim")  # the share of an episode that grows with the side
        eval_est = spec.eval.episodes * _EST_EPISODE_S * self._passes(arm, draws=1) * sim
        for task in spec.target_tasks:
            self._add(
                Job(
                    "eval/" + train.name.removeprefix("train/") + f"/{task}",
                    "eval",
                    EvalJob(
                        policy=str(self.path(train.name) / "policy"),
                        task=task,
                        episodes=spec.eval.episodes,
                        seed=spec.eval.seed,
                        max_steps=spec.eval.max_steps,
                        batch_episodes=spec.eval.batch_episodes,
                        policy_name=arm.name,
                    ).to_dict(),
                    deps=(train.name,),
                    estimate_s=eval_est,
                    cells=((arm.name, task, seed),),
                )
            )


def _seed_rank(name: str, seeds: list[int]) -> int:
    """-1 for a job no seed owns (demos, stand-ins), else the seed's place in `seeds`."""
    for part in name.split("/"):
        if part.startswith("seed") and part[4:].isdigit():
            return seeds.index(int(part[4:]))
    return -1


class UnionPlan(_PlanViews):
    """Several specs' plans on one root, run by one runner (one lock per root): their jobs, each once,
    seed-major across the specs (every spec's seed k before any spec's seed k+1), so a lane that one
    spec cannot use (its next job waits on a dependency) runs another spec's job."""

    def __init__(self, plans: list[GridPlan]):
        roots = {p.root for p in plans}
        if len(roots) != 1:
            raise ValueError(f"specs run together share one root; got {sorted(map(str, roots))}")
        self.plans, self.root = plans, plans[0].root
        seeds = list(dict.fromkeys(s for p in plans for s in p.spec.seeds))
        order: list[tuple[int, int, int, Job]] = []
        seen: dict[str, Job] = {}
        for i, plan in enumerate(plans):
            for j, job in enumerate(plan.jobs.values()):
                if job.name in seen:
                    if seen[job.name].params != job.params:  # names hash the params: cannot happen
                        raise ValueError(f"job {job.name} differs between specs")
                    continue
                seen[job.name] = job
                order.append((_seed_rank(job.name, seeds), i, j, job))
        self.jobs: dict[str, Job] = {job.name: job for *_, job in sorted(order, key=lambda t: t[:3])}
