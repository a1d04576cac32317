"""Seeded scene layouts with training and evaluation layouts disjoint by construction.

A layout is the random draw a simulator makes at reset (MetaWorld: object and goal positions).
Every episode is named by (task, split, index, base seed) and mapped to one integer layout seed:

    layout_seed = SPLIT_OFFSET[split] + blake2b(f"{task}/{base_seed}/{index}") mod 2**31

Training seeds lie in [0, 2**31) and evaluation seeds in [2**31, 2**32), so no evaluation
episode can ever reuse a training seed, whatever the indices or base seeds. Different seeds drive
independent PCG64 streams, so two layouts coincide only if two continuous uniform draws agree
exactly (probability zero); `tests/test_sim_env.py` checks that train and eval object / goal
positions never coincide. Hashing the task name into the seed keeps the layouts of different
tasks uncorrelated, and hashing the index keeps nearby episodes uncorrelated.
"""

from __future__ import annotations

import hashlib
from typing import Literal

Split = Literal["train", "eval"]

SPLIT_SPAN = 2**31
SPLIT_OFFSET: dict[str, int] = {"train": 0, "eval": SPLIT_SPAN}


def check_split(split: str) -> str:
    if split not in SPLIT_OFFSET:
        raise ValueError(f"unknown layout split {split!r}; choose from {sorted(SPLIT_OFFSET)}")
    return split


def layout_seed(task: str, split: Split, index: int, base_seed: int = 0) -> int:
    """The integer layout seed of episode `index` of `task` in `split` (see module docstring)."""
    check_split(split)
    if index < 0:
        raise ValueError(f"episode index must be >= 0, got {index=}")
    digest = hashlib.blake2b(f"{task}/{base_seed}/{index}".encode(), digest_size=8).digest()
    return SPLIT_OFFSET[split] + int.from_bytes(digest, "little") % SPLIT_SPAN


def split_of_seed(seed: int) -> str:
    """Which split a layout seed belongs to; raise ValueError outside both ranges."""
    for split, offset in SPLIT_OFFSET.items():
        if offset <= seed < offset + SPLIT_SPAN:
            return split
    raise ValueError(f"layout seed {seed} outside [0, {2 * SPLIT_SPAN}) (train then eval ranges)")
