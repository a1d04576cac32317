"""What every benchmark shares: timing, percentiles, the load average and the machine's description.

    with Timer() as t:
        work()
    t.seconds, t.cpu_seconds            # wall (perf_counter) and process CPU time (process_time)
    percentile([1, 2, 3, 4, 5], 90)     # 4.6: linear interpolation between closest ranks
    sample_stats(samples, "median", "p90")   # {"median": ..., "p90": ...}
    load_1min(), load_average(2)        # None where the platform has no getloadavg
    describe_machine("platform", cpus="cpu_count")   # {"platform": ..., "cpus": ...}

Each benchmark keeps its own JSON keys; this module only computes the values. It imports nothing
heavy: `robot-dift bench --help` imports every benchmark module.
"""

from __future__ import annotations

import math
import os
import platform
import statistics
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any


class Timer:
    """`with Timer() as t:` wall seconds (`t.seconds`, perf_counter) and process CPU seconds
    (`t.cpu_seconds`, process_time) of the block; `t.start` / `t.end` are the perf_counter readings
    (comparable across processes on one machine, for a window over several workers)."""

    __slots__ = ("start", "end", "cpu_start", "cpu_seconds")

    def __enter__(self) -> Timer:
        self.start, self.cpu_start = time.perf_counter(), time.process_time()
        return self

    def __exit__(self, *exc: object) -> None:
        self.end, self.cpu_seconds = time.perf_counter(), time.process_time() - self.cpu_start

    @property
    def seconds(self) -> float:
        return self.end - self.start


def percentile(values: Sequence[float], q: float) -> float:
    """The q-th percentile (0..100) by linear interpolation between closest ranks (numpy's default)."""
    xs = sorted(values)
    k = (len(xs) - 1) * (q / 100)
    lo, hi = math.floor(k), math.ceil(k)
    return xs[lo] + (xs[hi] - xs[lo]) * (k - lo)


def sample_stats(values: Sequence[float], *stats: str) -> dict[str, float]:
    """{stat: value} for stats among median, mean, min, max and pNN (the NN-th percentile)."""
    named: dict[str, Callable[[Sequence[float]], float]] = {
        "median": statistics.median,
        "mean": statistics.fmean,
        "min": min,
        "max": max,
    }
    out = {}
    for stat in stats:
        if stat in named:
            out[stat] = named[stat](values)
        elif stat.startswith("p") and stat[1:].isdigit():
            out[stat] = percentile(values, float(stat[1:]))
        else:
            raise ValueError(f"unknown statistic {stat!r}; choose from {', '.join(named)} or pNN")
    return out


def load_1min(ndigits: int | None = None) -> float | None:
    """The 1-minute load average (rounded to `ndigits` when given); None without os.getloadavg."""
    if not hasattr(os, "getloadavg"):
        return None
    load = os.getloadavg()[0]
    return load if ndigits is None else round(load, ndigits)


def load_average(ndigits: int | None = None) -> list[float] | None:
    """The 1, 5 and 15-minute load averages (each rounded to `ndigits` when given)."""
    if not hasattr(os, "getloadavg"):
        return None
    return [x if ndigits is None else round(x, ndigits) for x in os.getloadavg()]


def cpu_model() -> str:
    """The CPU's model name (platform.processor, else /proc/cpuinfo), or "unknown"."""
    if platform.processor():
        return platform.processor()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "unknown"


def _torch_version() -> str:
    import torch  # heavy: only when a benchmark asks, so `bench --help` stays fast

    return torch.__version__


def _torch_threads() -> int:
    import torch  # heavy: see _torch_version

    return torch.get_num_threads()


def _cpu_capability() -> str:
    import torch  # heavy: see _torch_version

    return torch.backends.cpu.get_cpu_capability()


def _native_bf16() -> bool:
    from robot_dift.precision import native_bf16  # lazy: imports torch

    return native_bf16("cpu")


MACHINE_FACTS: dict[str, Callable[[], Any]] = {
    "platform": platform.platform,
    "cpu_capability": _cpu_capability,  # torch's kernel level: "AVX2", "AVX512", "AMX", ...
    "native_bf16": _native_bf16,  # AVX512-BF16 or AMX: bf16 rows run natively, else emulated
    "python": platform.python_version,
    "cpu_count": os.cpu_count,
    "cpu": cpu_model,
    "torch": _torch_version,
    "torch_threads": _torch_threads,
}


def describe_machine(*facts: str, **renamed: str) -> dict[str, Any]:
    """{fact: value} for each fact named (of MACHINE_FACTS), then {key: value of fact} for each
    key=fact: `describe_machine("platform", cpus="cpu_count")`. Each benchmark keeps its own keys."""
    wanted = {**{f: f for f in facts}, **renamed}
    unknown = sorted(set(wanted.values()) - set(MACHINE_FACTS))
    if unknown:
        raise ValueError(f"unknown machine fact(s) {unknown}; choose from {', '.join(MACHINE_FACTS)}")
    return {key: MACHINE_FACTS[fact]() for key, fact in wanted.items()}


def timed_evaluate(policy_factory: Callable[[], Any], tasks: Sequence[str], **kwargs: Any):
    """One closed-loop `evaluate(policy_factory, tasks, **kwargs)` into a fresh temporary folder
    (policy loading and env creation included): (its result, its episode records, wall seconds)."""
    from robot_dift.eval.rollout import evaluate, read_records  # heavy: imports the simulator stack

    with tempfile.TemporaryDirectory() as tmp:
        with Timer() as t:
            result = evaluate(policy_factory, tasks, out_dir=tmp, progress=False, **kwargs)
        records = read_records(Path(tmp))
    return result, records, t.seconds


def command_line(args: Any) -> str | None:
    """The exact command a result came from (`robot-dift` records it on the parsed arguments)."""
    return getattr(args, "command_line", None)


def bench_main(benchmark: str, argv: Sequence[str] | None = None) -> int:
    """`python -m robot_dift.bench.<module>`: the same as `robot-dift bench <benchmark> ...`."""
    from robot_dift.bench.cli import register_cli  # lazy: bench.cli imports every benchmark module
    from robot_dift.errors import run_command

    return run_command(register_cli, ["bench", benchmark, *(sys.argv[1:] if argv is None else argv)])
