"""Precision that fits the device: every precision default is "auto", resolved once and recorded.

Rule (one place; every component asks it):

- on CUDA, "auto" is what the component (or its preset) prefers: bf16 where the GPU supports it;
- on a CPU, "auto" is bf16 only where the CPU computes bf16 natively - AVX512-BF16 or AMX, both
  reported by torch - and fp32 elsewhere. On an AVX2-only CPU torch emulates bf16:
  the tiny teacher VAE's encoder measured 212 ms per 64 px frame in fp32 and 8,965 ms in bf16
  autocast (42x) on an AMD EPYC with AVX2 only, at load 15 (docs/measured/precision_cpu.json).
- an explicit "bf16" is honoured everywhere, but on a CPU without native bf16 it is flagged as
  emulated (`ResolvedPrecision.emulated`), logged, and marked in benchmark rows.

Components name their preference (`prefer`): what "auto" becomes where the hardware computes it
natively. The teacher's U-Net prefers fp32 at its tiny width (measured faster), so its "auto" is fp32
everywhere; the teacher's VAE and the paper preset's training prefer bf16.

    from robot_dift.precision import resolve_precision
    p = resolve_precision("auto", "cpu", prefer="bf16")   # ResolvedPrecision(resolved="fp32", reason=...)
    p.as_dict()                                           # written into the run's config / log
"""

from __future__ import annotations

import functools
import logging
import platform
from dataclasses import asdict, dataclass
from typing import Literal

import torch

Precision = Literal["auto", "fp32", "bf16", "fp16"]
PRECISION_CHOICES: tuple[str, ...] = ("auto", "fp32", "bf16", "fp16")
TORCH_DTYPES: dict[str, torch.dtype] = {"fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}
# accelerate's mixed_precision spelling of the same choices
ACCELERATE_NAMES: dict[str, str] = {"fp32": "no", "bf16": "bf16", "fp16": "fp16"}
_FROM_ACCELERATE: dict[str, str] = {"no": "fp32", "bf16": "bf16", "fp16": "fp16", "auto": "auto"}

log = logging.getLogger(__name__)
_warned: set[str] = set()


def _warn_once(message: str) -> None:
    if message not in _warned:
        _warned.add(message)
        log.warning(message)


@functools.cache
def cpu_model() -> str:
    """The CPU's model name (from /proc/cpuinfo on Linux; platform.processor() elsewhere)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def cpu_bf16_support() -> dict[str, bool]:
    """What torch reports about native bf16 on this CPU: AVX512-BF16 and AMX tiles."""
    return {
        "avx512_bf16": bool(torch.cpu._is_avx512_bf16_supported()),
        "amx": bool(torch.cpu._is_amx_tile_supported()),
    }


def cpu_capability() -> dict[str, object]:
    """The CPU facts recorded beside every timing: model, torch's capability level, native bf16."""
    support = cpu_bf16_support()
    return {
        "cpu_model": cpu_model(),
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),  # e.g. "AVX2", "AVX512", "AMX"
        **support,
        "native_bf16": support["avx512_bf16"] or support["amx"],
    }


def native_bf16(device: torch.device | str = "cpu") -> bool:
    """Whether `device` computes bf16 natively (CUDA: torch.cuda.is_bf16_supported; CPU: AVX512-BF16 or AMX)."""
    kind = torch.device(device).type
    if kind == "cuda":
        return bool(torch.cuda.is_available() and torch.cuda.is_bf16_supported())
    if kind == "cpu":
        support = cpu_bf16_support()
        return support["avx512_bf16"] or support["amx"]
    return False  # mps, meta, ...: no claim


@dataclass(frozen=True)
class ResolvedPrecision:
    """One component's precision: what was asked, what it runs at, and why."""

    requested: str  # "auto" | "fp32" | "bf16" | "fp16"
    resolved: str  # "fp32" | "bf16" | "fp16"
    device: str  # "cpu", "cuda", ...
    reason: str
    emulated: bool = False  # bf16 on a CPU without native bf16 (honoured because it was asked for)
    what: str = "precision"  # the component it is for (in logs and records)

    @property
    def dtype(self) -> torch.dtype:
        return TORCH_DTYPES[self.resolved]

    @property
    def accelerate(self) -> str:
        """accelerate's `mixed_precision` name: "no" | "bf16" | "fp16"."""
        return ACCELERATE_NAMES[self.resolved]

    def as_dict(self) -> dict[str, object]:
        return {**asdict(self), **{k: v for k, v in cpu_capability().items() if self.device == "cpu"}}


def check_precision(value: str, what: str = "precision", allowed: tuple[str, ...] = PRECISION_CHOICES) -> str:
    """Raise a one-line error naming the bad value and the allowed ones."""
    if value not in allowed:
        raise ValueError(f"{what}={value!r}; allowed: {', '.join(allowed)}")
    return value


def resolve_precision(
    requested: str, device: torch.device | str = "cpu", prefer: str = "bf16", what: str = "precision"
) -> ResolvedPrecision:
    """The one device rule for precision (module docstring). `requested` and `prefer` may use
    accelerate's spelling ("no" for fp32). `what` names the component in errors and the log."""
    req = _FROM_ACCELERATE.get(requested, requested)
    check_precision(req, what)
    pref = _FROM_ACCELERATE.get(prefer, prefer)
    check_precision(pref, f"{what} preference", ("fp32", "bf16", "fp16"))
    dev = torch.device(device)
    kind = dev.type
    if req == "fp16" and kind != "cuda":
        raise ValueError(
            f"{what}='fp16' needs a CUDA device (got {str(device)!r}); use 'auto', 'fp32' or 'bf16'"
        )
    if req != "auto":
        emulated = req == "bf16" and kind == "cpu" and not native_bf16(dev)
        reason = "asked for explicitly"
        if emulated:
            cap = torch.backends.cpu.get_cpu_capability()
            reason += (
                f"; this CPU ({cap}) has no native bf16 (AVX512-BF16/AMX), so bf16 runs emulated and slow"
            )
            _warn_once(f"{what}: bf16 on a CPU without native bf16 ({cap}): expect it to run many times "
                       "slower than fp32; 'auto' picks fp32 here")  # fmt: skip
        return ResolvedPrecision(requested, req, kind, reason, emulated, what=what)
    if pref == "fp32":
        return ResolvedPrecision(
            requested, "fp32", kind, "auto: the component prefers fp32 on every device", what=what
        )
    if kind == "cuda":
        if pref == "bf16" and not native_bf16(dev):
            return ResolvedPrecision(
                requested, "fp32", kind, "auto: this GPU does not support bf16", what=what
            )
        return ResolvedPrecision(
            requested, pref, kind, f"auto: CUDA, the component's preference ({pref})", what=what
        )
    if kind == "cpu" and pref == "bf16":
        cap = torch.backends.cpu.get_cpu_capability()
        if native_bf16(dev):
            return ResolvedPrecision(
                requested, "bf16", kind, f"auto: this CPU ({cap}) computes bf16 natively", what=what
            )
        return ResolvedPrecision(
            requested,
            "fp32",
            kind,
            f"auto: this CPU ({cap}) has no native bf16 (AVX512-BF16/AMX); bf16 would be emulated",
            what=what,
        )
    return ResolvedPrecision(requested, "fp32", kind, f"auto: {pref} is not used on {kind}; fp32", what=what)
