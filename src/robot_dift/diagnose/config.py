"""The one config of every diagnostic kind, and the helpers all kinds share (scenes, results, progress).

Every frame and point set is a function of this config: layouts are `robot_dift.sim.layouts` seeds
(task, split, episode, base seed), points come from `seed`, and `DiagnoseConfig.to_dict()` is
written as the result's "config", so a result can be reproduced from its own JSON.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields
from typing import Any

from robot_dift.diagnose.features import NOISE_MODES, FeatureSource
from robot_dift.diagnose.groundtruth import object_body_of
from robot_dift.sim.render import METAWORLD_CAMERAS

PAIR_TYPES = ("moved", "camera", "time")


@dataclass
class DiagnoseConfig:
    """Knobs of all kinds (each kind reads the ones it needs).

    tasks / camera / size:  MetaWorld tasks (with an object in `groundtruth.TASK_OBJECTS`), the
                            camera every kind renders, the square render side in pixels
    episodes:               layout indices of `split` (sensitivity uses the first two as its two scenes)
    seed:                   surface-point sampling, random draws (probe offsets) and the keyed noise
                            of stochastic encoders (raw DIFT)
    encoder_noise:          that noise: "per-image" (image i of a call: key i) or "shared" (key 0 for all)
    points:                 correspondence: visible source points per frame pair
    sensitivity_points:     points per scene in the sensitivity matrices (the paper: 5)
    pairs, pair_camera:     correspondence frame pairs; the second camera of the "camera" pair
    move_mm, move_deg:      "moved" pair: root translation (world x, y, z) and rotation about world z
    demo_steps, time_stride, time_pairs: "time" pairs: expert rollout length, frame gap, how many pairs
    grid:                   common grid for CKA / energy cosine / entropy on a shared grid
    perturb_mm, perturb_deg: perturbation magnitudes (per world axis; joints use mm or deg)
    probe_samples, probe_max_mm, probe_max_deg, probe_grid: ridge probe data set and its feature grid
    wrong_task:             caption: whose instruction is the wrong one (None: the next task alphabetically)
    """

    tasks: tuple[str, ...] = ("button-press-v3", "peg-insert-side-v3")
    camera: str = "corner"
    size: int = 256
    episodes: tuple[int, ...] = (0, 1, 2)
    split: str = "eval"
    layout_seed: int = 0  # base seed hashed into every layout seed
    seed: int = 0
    encoder_noise: str = "per-image"
    points: int = 64
    sensitivity_points: int = 5
    pairs: tuple[str, ...] = PAIR_TYPES
    pair_camera: str = "corner3"
    move_mm: tuple[float, float, float] = (30.0, 20.0, 0.0)
    move_deg: float = 15.0
    demo_steps: int = 120
    time_stride: int = 1
    time_pairs: int = 2
    grid: int = 16
    perturb_mm: tuple[float, ...] = (1.0, 2.0, 5.0, 10.0)
    perturb_deg: tuple[float, ...] = (1.0, 2.0, 5.0)
    probe_samples: int = 48
    probe_max_mm: float = 10.0
    probe_max_deg: float = 10.0
    probe_grid: int = 6
    wrong_task: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)  # free-form notes recorded with the result

    def __post_init__(self):
        for name in ("tasks", "episodes", "pairs", "perturb_mm", "perturb_deg", "move_mm"):
            value = getattr(self, name)
            if isinstance(value, str):
                raise ValueError(f"{name} must be a sequence, got the string {value!r}")
            setattr(self, name, tuple(value))
        if not self.tasks:
            raise ValueError("DiagnoseConfig.tasks is empty; give at least one task")

        for task in self.tasks:
            object_body_of(task)  # KeyError naming the task (and a close match) before any work starts
        for cam in (self.camera, self.pair_camera):
            if cam not in METAWORLD_CAMERAS:
                raise ValueError(f"unknown camera {cam!r}; valid cameras: {', '.join(METAWORLD_CAMERAS)}")
        if not 16 <= self.size <= 1024:
            raise ValueError(f"{self.size=} must be in [16, 1024] pixels")
        if not self.episodes or min(self.episodes) < 0:
            raise ValueError(f"{self.episodes=} must be non-empty, non-negative layout indices")
        if self.encoder_noise not in NOISE_MODES:
            raise ValueError(f"{self.encoder_noise=}: choose from {', '.join(NOISE_MODES)}")
        bad = [p for p in self.pairs if p not in PAIR_TYPES]
        if bad or not self.pairs:
            raise ValueError(f"{self.pairs=}: choose from {', '.join(PAIR_TYPES)}")
        if self.points < 1 or self.sensitivity_points < 2:
            raise ValueError(
                f"need points >= 1 and sensitivity_points >= 2; got {self.points=}, {self.sensitivity_points=}"
            )
        if len(self.move_mm) != 3:
            raise ValueError(f"{self.move_mm=} must be (x, y, z) millimetres")
        if self.grid < 1 or self.probe_grid < 1:
            raise ValueError(f"{self.grid=} and {self.probe_grid=} must be >= 1")
        if self.probe_samples < 8:
            raise ValueError(f"{self.probe_samples=} must be >= 8 (train and held-out split)")
        if self.time_stride < 1 or self.time_pairs < 1 or self.demo_steps < self.time_stride:
            raise ValueError(
                f"need 1 <= time_stride <= demo_steps and time_pairs >= 1; got {self.time_stride=}, {self.demo_steps=}, {self.time_pairs=}"
            )

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> DiagnoseConfig:
        known = {f.name for f in fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown DiagnoseConfig keys {sorted(unknown)}")
        return cls(**data)


# ---------------------------------------------------------------------------- results


def new_result(kind: str, config: DiagnoseConfig, sources: Sequence[FeatureSource]) -> dict[str, Any]:
    """The skeleton every kind fills: {"kind", "config", "encoders": {name: {...}}, "ground_truth", "notes"}.

    Also seeds every stochastic source's noise from `config` (seed, encoder_noise), so a kind's
    numbers follow from its recorded config whoever built the sources."""
    names = [s.name for s in sources]
    if len(set(names)) != len(names):
        raise ValueError(f"feature source names repeat: {names}")
    for s in sources:
        s.set_noise(config.seed, config.encoder_noise)
    return {
        "kind": kind,
        "config": config.to_dict(),
        "sources": {s.name: s.describe() for s in sources},
        "encoders": {
            s.name: {"primary_map": s.primary, "maps": {}, "tasks": {}, "notes": []} for s in sources
        },
        "ground_truth": {},
        "notes": [],
    }


def mean_metrics(rows: Iterable[Mapping[str, Any]]) -> dict[str, Any]:
    """Per-key mean of the numeric entries of several metric dicts (keys present in any row);
    a string entry (e.g. a resolution) is kept when every row that has it agrees."""
    rows = list(rows)
    keys = list(dict.fromkeys(k for r in rows for k in r))
    out: dict[str, Any] = {}
    for k in keys:
        present = [r[k] for r in rows if k in r]
        if all(isinstance(v, str) for v in present) and len(set(present)) == 1:
            out[k] = present[0]
            continue
        vals = [v for v in present if isinstance(v, int | float) and not isinstance(v, bool)]
        vals = [v for v in vals if math.isfinite(v)]
        if vals:
            out[k] = float(sum(vals) / len(vals))
    return out


def finish_encoder(entry: dict[str, Any]) -> None:
    """Fill an encoder entry's "maps" (means over tasks) and its top-level metrics (its primary map's)."""
    tasks = entry["tasks"]
    maps = list(dict.fromkeys(m for t in tasks.values() for m in t.get("maps", {})))
    entry["maps"] = {
        m: mean_metrics(t["maps"][m] for t in tasks.values() if m in t.get("maps", {})) for m in maps
    }
    primary = entry["maps"].get(entry["primary_map"], {})
    for k, v in primary.items():
        entry.setdefault(k, v)


def json_ready(result: Mapping[str, Any]) -> dict[str, Any]:
    """The result without in-memory plot payloads (keys starting with '_'), NaN -> None."""

    def clean(x):
        if isinstance(x, Mapping):
            return {k: clean(v) for k, v in x.items() if not str(k).startswith("_")}
        if isinstance(x, list | tuple):
            return [clean(v) for v in x]
        if isinstance(x, float) and not math.isfinite(x):
            return None
        return x

    return clean(result)


# ---------------------------------------------------------------------------- progress

_T0 = time.monotonic()


def log(kind: str, message: str) -> None:
    """One progress line on stderr: elapsed seconds, the kind, the message."""
    print(f"[diagnose {kind} {time.monotonic() - _T0:7.1f}s] {message}", file=sys.stderr, flush=True)
