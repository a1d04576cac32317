"""Worker-process set-up shared by demonstration generation and evaluation.

Kept free of heavy imports: a spawned worker runs `limit_threads` before numpy, MuJoCo's GL
backend or torch start their thread pools, so W workers on W cores do not oversubscribe them
(two single-threaded simulator processes each run at full single-process speed here).
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import sys

THREAD_VARS = ("LP_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def limit_threads(threads: int = 1) -> None:
    """Pin every thread pool a simulator worker may start to `threads` threads."""
    for var in THREAD_VARS:
        os.environ[var] = str(threads)
    os.environ.setdefault("MUJOCO_GL", "egl")
    torch = sys.modules.get("torch")  # only evaluation workers import torch
    if torch is not None:
        torch.set_num_threads(threads)


@contextlib.contextmanager
def worker_environment(threads: int = 1):
    """Set the thread variables in this process while workers are spawned (they inherit them)."""
    saved = {var: os.environ.get(var) for var in THREAD_VARS}
    for var in THREAD_VARS:
        os.environ[var] = str(threads)
    try:
        yield
    finally:
        for var, value in saved.items():
            if value is None:
                os.environ.pop(var, None)
            else:
                os.environ[var] = value


def mp_context(method: str = "spawn") -> mp.context.BaseContext:
    """A spawn (default) or forkserver context: fork is unsafe once a GL context or torch exists."""
    if method not in ("spawn", "forkserver"):
        raise ValueError(f"worker start method must be 'spawn' or 'forkserver', got {method!r}")
    return mp.get_context(method)
