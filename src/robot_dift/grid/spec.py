"""A comparison grid's specification (TOML): the arms, the tasks, the seeds, the episodes, the budgets.

    name = "cpu-table1"
    preset = "tiny"
    seeds = [0, 1, 2]                  # training seeds: one policy per (arm, seed)
    reference = "resnet18-gn"          # paired differences are measured from this arm
    [tasks]
    target = ["button-press-topdown-v3", "coffee-button-v3", ...]   # or suite = "mw-24-contact"
    pretrain = ["drawer-close-v3", ...]                             # Stage I's data (the DROID stand-in)
    [data]      image_size, cameras, use_state, pretrain_episodes, target_episodes
    [standins]  teacher_vae_steps, teacher_unet_steps, teacher_budget_s, teacher_vae_precision,
                teacher_unet_precision, dino_steps, dino_budget_s, latent_steps, latent_budget_s,
                random_frames (CPU scale: the project's own teachers),
                sd_source, dino_source, latent_source (paper scale: weights the user has)
    [budgets]   stage1_steps, stage1_batch, stage1_budget_s, stage2_steps, stage2_batch, stage2_budget_s,
                finetune_steps, finetune_budget_s, policy_lr, noise_samples, ddim_steps. The *_budget_s
                fields are wall-clock caps, off by default in [budgets] ("none" in TOML, which has no null): a
                cap makes the step count depend on the machine and its load, so a comparison is
                steps-matched unless a spec says otherwise. The shipped CPU specs give every stand-in a
                step count too, so a stand-in rebuilt later (a new root) is the same model.
    [eval]      episodes, max_steps, seed, batch_episodes
    [resources.<kind>]  what a cluster job asks for (cpus, gpus, mem_gb, time_min, partition, ...; see
                grid/resources.py); read by `--executor slurm`, never part of a job's name
    [[targets]]                        # optional: what the report checks (each printed met / not met)
    name = "floor-to-ceiling"; arms = ["oracle-state"]; minus = "blind"; at_least = 0.30
    [[arms]]
    name = "robot-dift"                # the row label
    encoder = "robot-dift"             # a registry name (robot-dift encoders)
    readout = "s2fpn"                  # s2fpn | concat | single | native
    maps = ["us3", "us6", "us8"]       # readout maps (optional; the encoder's defaults)
    stage1 = "anneal"                  # none | anneal | constant | no-align   (encoders with a Teacher)
    training = "stage2"                # stage2: Stage I then frozen | finetune: direct fine-tuning on the target data
    encoder_options = { ensemble_size = 8 }                     # encoder config fields

Every error (an unknown encoder, task or field; a readout the encoder cannot feed; a Stage I for
an encoder without a Teacher) is raised while loading, before any work, naming the field.
"""

from __future__ import annotations

import difflib
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from robot_dift.encoders import ENCODERS, get_spec
from robot_dift.grid.resources import Resources, parse_resources
from robot_dift.precision import check_precision
from robot_dift.readout.build import READOUT_KINDS
from robot_dift.sim.suites import check_task, get_suite

STAGE1_MODES = ("none", "anneal", "constant", "no-align")
TRAININGS = ("stage2", "finetune", "vla")  # vla: robot_dift.grid.vla_jobs
SPECS_DIR = Path(__file__).parent / "specs"


class SpecError(ValueError):
    """A grid spec that cannot run; the message names the field."""


def _check_keys(where: str, data: dict, allowed: list[str]) -> None:
    for key in data:
        if key not in allowed:
            hint = difflib.get_close_matches(key, allowed, n=1)
            raise SpecError(
                f"{where}: unknown field {key!r}"
                + (f" (did you mean {hint[0]!r}?)" if hint else "")
                + f"; allowed: {', '.join(allowed)}"
            )


def _build(cls, where: str, data: dict):
    _check_keys(where, data, [f.name for f in fields(cls)])
    try:
        return cls(**data)
    except (TypeError, ValueError) as err:
        raise SpecError(f"{where}: {err}") from None


@dataclass(frozen=True)
class Arm:
    name: str
    encoder: str
    readout: str = "s2fpn"
    maps: tuple[str, ...] | None = None
    stage1: str = "none"
    training: str = "stage2"
    encoder_options: dict[str, Any] = field(default_factory=dict)
    description: str = ""
    tower: tuple[str, ...] = ()  # training "vla": further tower parts "encoder[@source][:map]"

    def check(self, where: str) -> None:
        if self.encoder not in ENCODERS:
            hint = difflib.get_close_matches(self.encoder, ENCODERS, n=1)
            raise SpecError(
                f"{where}.encoder: unknown encoder {self.encoder!r}"
                + (f" (did you mean {hint[0]!r}?)" if hint else "")
                + f"; known: {', '.join(ENCODERS)}"
            )
        spec = get_spec(self.encoder)
        if self.readout not in READOUT_KINDS:
            raise SpecError(f"{where}.readout: {self.readout!r}; allowed: {', '.join(READOUT_KINDS)}")
        if self.readout not in spec.readouts:
            raise SpecError(
                f"{where}.readout: encoder {self.encoder!r} cannot feed {self.readout!r}; it supports "
                f"{', '.join(spec.readouts)}"
            )
        if self.readout == "single" and (self.maps is None or len(self.maps) != 1):
            raise SpecError(
                f"{where}.maps: readout 'single' reads exactly one map; give maps = [\"us6\"] or similar"
            )
        if self.stage1 not in STAGE1_MODES:
            raise SpecError(f"{where}.stage1: {self.stage1!r}; allowed: {', '.join(STAGE1_MODES)}")
        if self.stage1 != "none" and not spec.stage1:
            raise SpecError(
                f'{where}.stage1: encoder {self.encoder!r} has no Teacher, so no Stage I; use stage1 = "none"'
            )
        if spec.stage1 and self.stage1 == "none" and self.training == "stage2":
            control = (
                f" (for the encoder before Stage I use {spec.before_stage1})" if spec.before_stage1 else ""
            )
            raise SpecError(
                f"{where}.stage1: {self.encoder!r} is adapted in Stage I before Stage II; give stage1 = "
                f'"anneal", "constant" or "no-align"{control}'
            )
        if self.training not in TRAININGS:
            raise SpecError(f"{where}.training: {self.training!r}; allowed: {', '.join(TRAININGS)}")
        if self.tower and self.training != "vla":
            raise SpecError(f'{where}.tower: tower parts are for training = "vla"; got {self.training!r}')
        if self.training == "finetune" and not spec.stage1:
            raise SpecError(
                f"{where}.training: direct fine-tuning trains an encoder with a Teacher; {self.encoder!r} has none"
            )
        if self.training == "finetune" and self.stage1 == "none":
            raise SpecError(
                f"{where}.stage1: direct fine-tuning runs the Stage I recipe; give its alignment mode"
            )
        known = {f.name for f in fields(spec.config_class)} - {"name", "source"}
        _check_keys(f"{where}.encoder_options", self.encoder_options, sorted(known))


@dataclass(frozen=True)
class Tasks:
    target: tuple[str, ...] = ()
    suite: str | None = None
    pretrain: tuple[str, ...] = ()


@dataclass(frozen=True)
class Data:
    image_size: int = 64
    cameras: tuple[str, ...] = ("corner", "gripperPOV")
    use_state: bool = True
    pretrain_episodes: int = 8
    target_episodes: int = 25
    # paper scale: datasets the user has (a LeRobot v3 folder such as DROID, robomimic HDF5) in place
    # of generated MetaWorld demonstrations
    pretrain_dataset: str | None = None
    target_dataset: str | None = None


def _none_or_positive(obj, names: tuple[str, ...], unit: str, integer: bool) -> None:
    """Each field: None ("none" in TOML, which has no null) or a positive number."""
    for f in names:
        value = getattr(obj, f)
        if isinstance(value, str) and value.lower() == "none":
            object.__setattr__(obj, f, None)
        elif value is not None and (
            isinstance(value, bool) or not isinstance(value, int if integer else int | float) or value <= 0
        ):
            raise ValueError(f'{f}={value!r} must be a positive {unit} or "none"')


@dataclass(frozen=True)
class Standins:
    """The CPU stand-ins (trained once, shared by every arm). Each trains for its step count; a
    *_budget_s is a wall-clock cap on top (off with "none"). With a step count, a stand-in retrained
    on another day or machine is the same model (bitwise on one machine), so cells made from it before
    and after pair; with only a time budget, its step count depends on the machine's load."""

    teacher_vae_steps: int | None = None  # None: the time budget decides (30% of it for the VAE)
    teacher_unet_steps: int | None = None
    teacher_budget_s: float | None = 420.0
    # the teacher's autocast: "auto" is pinned when the plan is made, to what this machine's CPU computes
    # natively (bf16 with AVX512-BF16 or AMX, else fp32: robot_dift.precision), and the pinned value names
    # the teacher job, so a teacher trained in bf16 and one trained in fp32 are two jobs and their cells
    # never pair. "bf16" on a CPU without native bf16 rebuilds the archived cells' teacher, emulated (slow)
    teacher_vae_precision: str = "auto"
    teacher_unet_precision: str = "auto"
    dino_steps: int | None = None  # None: as many as dino_budget_s allows at the measured speed
    dino_budget_s: float | None = 420.0
    random_frames: int = 600
    sd_source: str | None = None  # paper scale: SD2.1 (no teacher is trained)
    dino_source: str | None = None  # paper scale: DINOv2 weights (no stand-in is trained)
    # the fast latent encoder distilled from the teacher's VAE (arms with latent_encoder = "tiny" and no
    # latent_encoder_source): its steps and cap, or a TAESD folder to use instead
    latent_steps: int | None = None
    latent_budget_s: float | None = 600.0
    latent_source: str | None = None

    def __post_init__(self):
        _none_or_positive(
            self, ("teacher_vae_steps", "teacher_unet_steps", "dino_steps", "latent_steps"), "integer", True
        )
        _none_or_positive(
            self, ("teacher_budget_s", "dino_budget_s", "latent_budget_s"), "number of seconds", False
        )
        for f in ("teacher_vae_precision", "teacher_unet_precision"):
            check_precision(getattr(self, f), f, ("auto", "fp32", "bf16"))
        if (self.teacher_vae_steps is None) != (self.teacher_unet_steps is None):
            raise ValueError("teacher_vae_steps and teacher_unet_steps go together: give both or neither")
        for what, steps, budget in (
            ("teacher", self.teacher_vae_steps, self.teacher_budget_s),
            ("dino", self.dino_steps, self.dino_budget_s),
            ("latent", self.latent_steps, self.latent_budget_s),
        ):
            if steps is None and budget is None:
                raise ValueError(f"the {what} stand-in needs a step count or {what}_budget_s")


@dataclass(frozen=True)
class Budgets:
    stage1_steps: int = 150
    stage1_batch: int = 16
    stage1_budget_s: float | None = None  # None: the step count alone (the same for every arm)
    stage2_steps: int = 2000
    stage2_batch: int = 32
    stage2_budget_s: float | None = None
    # direct fine-tuning: finetune_steps of the Stage I recipe on the target data (None: stage2_steps)
    finetune_steps: int | None = None
    finetune_budget_s: float | None = None
    policy_lr: float = 1e-3
    noise_samples: int = 4
    ddim_steps: int = 8
    # training = "vla" arms (robot_dift.grid.vla_jobs): OpenVLA's LoRA recipe at CPU scale
    vla_steps: int = 300
    vla_batch: int = 16
    vla_lr: float = 5e-4
    vla_mode: str = "lora"

    def __post_init__(self):
        _none_or_positive(self, ("finetune_steps",), "integer", True)
        _none_or_positive(
            self,
            ("stage1_budget_s", "stage2_budget_s", "finetune_budget_s"),
            "number of seconds (no cap)",
            False,
        )


@dataclass(frozen=True)
class Eval:
    episodes: int = 50
    max_steps: int = 250
    seed: int = 0  # the evaluation layouts: the same for every arm (paired)
    batch_episodes: int = 8


@dataclass(frozen=True)
class Target:
    """A difference the report checks: some arm of `arms` (all of them with `every = true`) minus `minus`,
    on `on` ("average" or "contact_sensitive_average"), is at least `at_least` and resolved (its
    Holm-corrected seed-level interval over the spec's targets excludes 0)."""

    name: str
    arms: tuple[str, ...]
    minus: str
    at_least: float = 0.0
    on: str = "average"
    every: bool = False
    description: str = ""

    def __post_init__(self):
        if not self.arms:
            raise ValueError(f"target {self.name!r}: arms={self.arms!r} names no arm")
        if self.on not in ("average", "contact_sensitive_average"):
            raise ValueError(f"on={self.on!r}; allowed: 'average', 'contact_sensitive_average'")
        if isinstance(self.at_least, bool) or not isinstance(self.at_least, int | float):
            raise ValueError(f"at_least={self.at_least!r} must be a number")


@dataclass(frozen=True)
class GridSpec:
    name: str
    arms: tuple[Arm, ...]
    tasks: Tasks
    seeds: tuple[int, ...] = (0, 1, 2)
    preset: str = "tiny"
    reference: str | None = None
    data: Data = Data()
    standins: Standins = Standins()
    budgets: Budgets = Budgets()
    eval: Eval = Eval()
    description: str = ""
    notes: str = ""
    targets: tuple[Target, ...] = ()
    resources: dict[str, Resources] = field(default_factory=dict)  # per job kind (grid/resources.py)

    @property
    def target_tasks(self) -> tuple[str, ...]:
        return self.tasks.target or tuple(get_suite(self.tasks.suite).tasks)

    def arm(self, name: str) -> Arm:
        for arm in self.arms:
            if arm.name == name:
                return arm
        raise KeyError(f"no arm {name!r} in grid {self.name!r}; arms: {', '.join(a.name for a in self.arms)}")


def _tuple_fields(data: dict, names: tuple[str, ...]) -> dict:
    return {k: tuple(v) if k in names and isinstance(v, list) else v for k, v in data.items()}


def parse_spec(data: dict, where: str = "spec") -> GridSpec:
    top = [
        "name",
        "description",
        "notes",
        "preset",
        "seeds",
        "reference",
        "tasks",
        "data",
        "standins",
        "budgets",
        "eval",
        "arms",
        "targets",
        "resources",
    ]
    _check_keys(where, data, top)
    for key in ("name", "arms", "tasks"):
        if key not in data:
            raise SpecError(f"{where}: missing field {key!r}")
    tasks = _build(Tasks, f"{where}.tasks", _tuple_fields(dict(data["tasks"]), ("target", "pretrain")))
    if bool(tasks.target) == bool(tasks.suite):
        raise SpecError(f'{where}.tasks: give exactly one of target = [...] or suite = "..."')
    try:
        targets = tasks.target or tuple(get_suite(tasks.suite).tasks)
        for task in (*targets, *tasks.pretrain):
            check_task(task)
    except (KeyError, ValueError) as err:
        raise SpecError(f"{where}.tasks: {err.args[0] if err.args else err}") from None
    overlap = set(targets) & set(tasks.pretrain)
    if overlap:
        raise SpecError(
            f"{where}.tasks: pretrain and target tasks must be disjoint; both hold {sorted(overlap)}"
        )
    arms = []
    for i, raw in enumerate(data["arms"]):
        w = f"{where}.arms[{i}]"
        if "name" not in raw or "encoder" not in raw:
            raise SpecError(f"{w}: an arm needs 'name' and 'encoder'")
        arm = _build(Arm, w, _tuple_fields(dict(raw), ("maps", "tower")))
        arm.check(f"{w} ({arm.name})")
        arms.append(arm)
    names = [a.name for a in arms]
    if len(set(names)) != len(names):
        raise SpecError(f"{where}.arms: arm names repeat: {sorted({n for n in names if names.count(n) > 1})}")
    targets = []
    for i, raw in enumerate(data.get("targets", [])):
        w = f"{where}.targets[{i}]"
        if not {"name", "arms", "minus"} <= set(raw):
            raise SpecError(f"{w}: a target needs 'name', 'arms' and 'minus'")
        target = _build(Target, w, _tuple_fields(dict(raw), ("arms",)))
        for arm_name in (*target.arms, target.minus):
            if arm_name not in names:
                raise SpecError(f"{w} ({target.name}): {arm_name!r} is not an arm; arms: {', '.join(names)}")
        targets.append(target)
    spec = GridSpec(
        name=data["name"],
        arms=tuple(arms),
        tasks=tasks,
        seeds=tuple(data.get("seeds", (0, 1, 2))),
        preset=data.get("preset", "tiny"),
        reference=data.get("reference"),
        data=_build(Data, f"{where}.data", _tuple_fields(dict(data.get("data", {})), ("cameras",))),
        standins=_build(Standins, f"{where}.standins", dict(data.get("standins", {}))),
        budgets=_build(Budgets, f"{where}.budgets", dict(data.get("budgets", {}))),
        eval=_build(Eval, f"{where}.eval", dict(data.get("eval", {}))),
        description=data.get("description", ""),
        notes=data.get("notes", ""),
        targets=tuple(targets),
        resources=parse_resources(
            data.get("resources", {}), f"{where}.resources", _check_keys, _build, SpecError
        ),
    )
    if spec.reference is not None and spec.reference not in names:
        raise SpecError(f"{where}.reference: {spec.reference!r} is not an arm; arms: {', '.join(names)}")
    if not spec.seeds or len(set(spec.seeds)) != len(spec.seeds):
        raise SpecError(f"{where}.seeds: {spec.seeds} must be distinct training seeds")
    if spec.preset not in ("tiny", "paper"):
        raise SpecError(f"{where}.preset: {spec.preset!r}; allowed: 'tiny', 'paper'")
    needs_pretrain = any(a.stage1 != "none" and a.training == "stage2" for a in arms)
    if needs_pretrain and not tasks.pretrain and spec.data.pretrain_dataset is None:
        raise SpecError(
            f"{where}.tasks.pretrain: arms with a Stage I need pretraining data: tasks.pretrain (MetaWorld "
            f"demonstrations, the DROID stand-in) or data.pretrain_dataset (e.g. DROID as LeRobot v3)"
        )
    for name, value in (
        ("eval.episodes", spec.eval.episodes),
        ("budgets.stage2_steps", spec.budgets.stage2_steps),
    ):
        if value < 1:
            raise SpecError(f"{where}.{name}: {value} must be >= 1")
    return spec


def load_spec(path_or_name: str | Path) -> GridSpec:
    """A spec file, or the name of one shipped with the project (table1, table2, cpu-table1, ...)."""
    path = Path(path_or_name)
    if not path.is_file():
        shipped = SPECS_DIR / f"{path_or_name}.toml"
        if not shipped.is_file():
            names = sorted(p.stem for p in SPECS_DIR.glob("*.toml"))
            raise SpecError(
                f"spec {str(path_or_name)!r} is neither a file nor a shipped spec ({', '.join(names)})"
            )
        path = shipped
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as err:
        raise SpecError(f"{path}: not valid TOML ({err})") from None
    return parse_spec(data, where=str(path))
