"""What each grid job asks a cluster for: `[resources.<kind>]` in a spec, read by the Slurm executor.

    [resources.stage1]                 # one table per kind: demos, teacher, dino, latent, stage1, stage2,
    gpus = 8                           #   finetune, eval (teacher, dino, latent: the CPU stand-ins)
    cpus = 8                           # per task (a training job with gpus > 1 runs one task per GPU)
    mem_gb = 400
    time_min = 1440                    # a job past its limit is signalled, requeued and resumes
    partition = "gpu"
    account = "my-lab"
    qos = "normal"
    constraint = "a100"
    nodes = 1                          # training across nodes: nodes x gpus tasks in all
    tasks_per_node = 1                 # a CPU job's processes (default: one per GPU, else 1)
    extra = { exclude = "node13", mail-type = "FAIL" }   # any other sbatch option, as given

Unset fields leave the choice to the cluster (its partition default memory, its default partition);
`time_min` unset asks for three times the plan's estimate of that job, at least 10 minutes. Resources
never enter a job's name: they change where and how a job runs, not what it computes.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field, fields
from typing import Any

# the job kinds a spec may give resources for; a training job is stage1, stage2 or finetune (vla: the
# VLA arms' training jobs)
RESOURCE_KINDS = ("demos", "teacher", "dino", "latent", "stage1", "stage2", "finetune", "vla", "eval")
TRAIN_KINDS = ("stage1", "stage2", "finetune")


@dataclass(frozen=True)
class Resources:
    cpus: int = 1
    gpus: int = 0
    mem_gb: float | None = None
    time_min: int | None = None
    partition: str | None = None
    account: str | None = None
    qos: str | None = None
    constraint: str | None = None
    nodes: int = 1
    tasks_per_node: int | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        for name, low in (("cpus", 1), ("gpus", 0), ("nodes", 1)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ValueError(f"{name}={value!r} must be an integer >= {low}")
        for name in ("time_min", "tasks_per_node"):
            value = getattr(self, name)
            if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
                raise ValueError(f"{name}={value!r} must be a positive integer")
        if self.mem_gb is not None and (
            isinstance(self.mem_gb, bool) or not isinstance(self.mem_gb, int | float) or self.mem_gb <= 0
        ):
            raise ValueError(f"mem_gb={self.mem_gb!r} must be a positive number of GB")
        for name in ("partition", "account", "qos", "constraint"):
            value = getattr(self, name)
            if value is not None and (not isinstance(value, str) or not value):
                raise ValueError(f"{name}={value!r} must be a non-empty string")
        if not isinstance(self.extra, dict):
            raise ValueError(f"extra={self.extra!r} must be a table of sbatch options")
        for key, value in self.extra.items():
            if not isinstance(value, str | int | float | bool):
                raise ValueError(f"extra.{key}={value!r} must be a string, number or boolean")

    def tasks(self, kind: str) -> int:
        """Tasks per node: a training job runs one process per GPU; any other job one process."""
        if self.tasks_per_node is not None:
            return self.tasks_per_node if kind in TRAIN_KINDS else 1
        return max(1, self.gpus) if kind in TRAIN_KINDS else 1

    def with_overrides(self, overrides: dict[str, Any]) -> Resources:
        """These resources with the command line's `--slurm-<field>` values (None: not given)."""
        given = {k: v for k, v in overrides.items() if v is not None and k != "extra"}
        extra = {**self.extra, **(overrides.get("extra") or {})}
        return dataclasses.replace(self, **given, extra=extra)


RESOURCE_FIELDS = tuple(f.name for f in fields(Resources))


def resource_kind(kind: str, params: dict[str, Any]) -> str:
    """The `[resources.<kind>]` table a job reads: its kind, a training job by stage and what it exports."""
    if kind != "train":
        return kind
    if params.get("stage") == "stage1":
        return "stage1" if params.get("export") == "backbone" else "finetune"
    return "stage2"


def parse_resources(
    data: dict, where: str, check_keys, build, error: type[Exception]
) -> dict[str, Resources]:
    """`[resources]` of a spec -> {kind: Resources}; unknown kinds and fields fail naming them (the
    spec's own `check_keys` / `build`, so the messages read like every other spec error)."""
    if not isinstance(data, dict):
        raise error(f"{where}: {data!r} must be tables [resources.<kind>]")
    check_keys(where, data, list(RESOURCE_KINDS))
    out = {}
    for kind, table in data.items():
        if not isinstance(table, dict):
            raise error(f"{where}.{kind}: {table!r} must be a table ([resources.{kind}])")
        out[kind] = build(Resources, f"{where}.{kind}", dict(table))
    return out
