"""Backbone and policy latency, side by side with the paper's baselines -> JSON + a table.

    robot-dift bench latency --preset tiny --out runs/bench/latency_tiny.json
    robot-dift bench latency --preset paper --repeats 5 --out runs/bench/latency_paper.json
    robot-dift bench latency --preset paper --dtype bf16 --views 2 --models robot_dift,dinov2_b14 --out l.json

Measured in one run on one machine, each (family, dtype) in a fresh spawned process (so peak
memory is that model's own), with warm-up calls, `--repeats` timed calls under
`torch.inference_mode`, and medians / p90:

  robot_dift               VAE + Student stopped after us8 + S2-FPN + readout (text cached)
  robot_dift_maps          VAE + truncated Student only: the encoder the ViT rows compare with
  robot_dift_full_unet     robot_dift without truncation (whole U-Net)
  robot_dift_no_text_cache robot_dift with both text encoders run every call
  robot_dift_autocast      robot_dift with fp32 weights under torch.autocast per call (bf16 only)
  robot_dift_naive         no truncation + autocast per call (bf16) + no text cache
  dift_n1, dift_n8         raw DIFT: VAE + U-Net (stopped after us8) on the latent noised at
                           t = 261, one noise draw / the DIFT paper's ensemble of 8 (batched)
  dinov2_b14, siglip_b16, clip_b16   transformers encoders at 224 px (paper preset)
  resnet18_gn              Diffusion Policy's ResNet-18-GN (width 64) at the frames' size (paper: 256 px)
  efficientnet_lite0       EfficientNet-Lite0 with its ImageNet weights (paper: 224 px; the efficientnet extra)
  head_ddim                the action head alone: DDIM over a 16-step chunk (steps as configured)
  policy_chunk             full policy per chunk, stateless: predict_trajectory on To frames
  policy_chunk_session     full policy per chunk with history reuse (InferenceSession): one new
                           frame embedded, the previous one cached

Images: 256 px (paper) / the preset's size (tiny) for the SD-based rows, 224 px (paper) for ViTs;
"views" images go through the backbone in one batched call. `ratio_to_dinov2` divides by
dinov2_b14 at the same views and dtype (the paper's Robot-DIFT / DINOv2 = 68 / 30 = 2.27 ms is
the anchor); `ratio_to_naive` divides the Robot-DIFT rows by robot_dift_naive. Those two compare
like with like only within one runtime and precision: the headline is `best_against_best`, each
model's fastest row over runtimes (torch, ONNX Runtime) and precisions in the same run divided by
DINOv2-B's fastest (`x DINOv2 best`). Rows ending in `_onnx` are the same models in ONNX Runtime.
A bf16 row on a CPU without AVX512-BF16/AMX is emulated and marked `*` (`emulated_bf16`).

At --preset paper, SD2.1 / CLIP / DINOv2 / SigLIP weights are used when present locally (a folder
via --sd-source, or the hub cache), else the same architectures are built from their configs with
random weights: cost does not depend on the weights (`--weights` chooses; the JSON records which).
Peak memory: the process's resident-set high-water mark during the measurement minus its size
before the model was built (Linux /proc; the mark is reset per measurement), or
torch.cuda.max_memory_allocated on GPU. On a shared CPU the figures are only as quiet as the
machine: the 1-minute load average is recorded with every row. Resumable: finished (family,
dtype) jobs are kept in OUT.partial.json and skipped when the same command is run again.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import statistics
import sys
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

from tqdm import tqdm

from robot_dift.bench.harness import Timer, cpu_model, describe_machine, load_1min, load_average, sample_stats
from robot_dift.bench.latency_models import (
    _BUILDERS,
    FAMILIES,
    MODELS,
    NOT_BACKBONE,
    ONNX_MODELS,
    SAME_MODEL_AS,
    TINY_VIT_SIZE,  # noqa: F401 (re-exported: the tiny ViT input size the rows use)
    WeightsMode,
    _Measure,
    _module_mb,
    onnx_available,
    row_available,
)
from robot_dift.constants import PRECISIONS
from robot_dift.io_utils import write_json_atomic
from robot_dift.policy.inference import (
    resolve_dtype,
)
from robot_dift.precision import resolve_precision

DEFAULT_REPEATS = {"tiny": 30, "paper": 5}
DEFAULT_WARMUP = {"tiny": 3, "paper": 1}


@dataclass
class LatencyConfig:
    preset: Literal["tiny", "paper"] = "tiny"
    dtypes: tuple[str, ...] = ("fp32", "bf16")
    views: tuple[int, ...] = (1, 2)
    repeats: int | None = None  # None: 30 (tiny) / 5 (paper)
    warmup: int | None = None  # None: 3 (tiny) / 1 (paper)
    models: tuple[str, ...] | None = None  # None: every row (the ONNX rows when onnxruntime is installed)
    device: str = "auto"  # auto: cuda when available, else cpu
    threads: int | None = None  # torch intra-op threads in each worker; None: torch's default
    weights: WeightsMode = "auto"
    sd_source: str | None = None  # SD2.1 folder / hub id (paper preset); None: the preset's
    latent_encoder_source: str | None = None  # tiny latent encoder folder / hub id; None: random weights
    compile: bool = False  # torch.compile the fast path (prepare_for_inference(compile=True))
    cuda_graphs: bool = False  # ... with mode="reduce-overhead" (CUDA graphs; CUDA only)
    seed: int = 0

    def __post_init__(self):
        if self.models is None:
            self.models = tuple(m for m in MODELS if row_available(m))  # optional packages installed
        self.dtypes, self.views, self.models = tuple(self.dtypes), tuple(self.views), tuple(self.models)
        if self.preset not in DEFAULT_REPEATS:
            raise ValueError(f"{self.preset=}; allowed: {', '.join(DEFAULT_REPEATS)}")
        bad = [d for d in self.dtypes if d not in PRECISIONS]
        if bad or not self.dtypes:
            raise ValueError(f"dtypes {self.dtypes} invalid ({bad}); allowed: fp32, bf16, fp16 (CUDA only)")
        if not self.views or any(v not in (1, 2) for v in self.views):
            raise ValueError(f"{self.views=}; allowed: 1 and/or 2 camera views")
        unknown = [m for m in self.models if m not in MODELS]
        if unknown or not self.models:
            raise ValueError(f"unknown model(s) {unknown}; choose from {', '.join(MODELS)}")
        self.repeats = DEFAULT_REPEATS[self.preset] if self.repeats is None else self.repeats
        self.warmup = DEFAULT_WARMUP[self.preset] if self.warmup is None else self.warmup
        if self.repeats < 1 or self.warmup < 0:
            raise ValueError(f"need repeats >= 1 and warmup >= 0; got {self.repeats=}, {self.warmup=}")
        if self.threads is not None and self.threads < 1:
            raise ValueError(f"{self.threads=} must be >= 1")
        if self.weights not in ("auto", "random", "pretrained"):
            raise ValueError(f"{self.weights=}; allowed: auto, random, pretrained")
        if self.device not in ("auto", "cpu", "cuda"):
            raise ValueError(f"{self.device=}; allowed: auto, cpu, cuda")
        if self.cuda_graphs and not self.compile:
            raise ValueError("cuda_graphs=True needs compile=True (CUDA graphs come from torch.compile)")
        onnx_rows = [m for m in self.models if m in ONNX_MODELS]
        if onnx_rows and (self.device == "cuda" or not onnx_available()):
            raise ValueError(
                f"rows {onnx_rows} need onnxruntime and onnxscript on the CPU (pip install 'robot-dift[onnx]')"
            )

    def jobs(self) -> list[tuple[str, str]]:
        """(family, dtype) pairs to run, each in its own process; ONNX Runtime rows run once, in fp32."""
        wanted = {MODELS[m][0] for m in self.models}
        onnx_families = ("onnx", "vit_onnx")  # ONNX Runtime rows: fp32 only, once
        jobs = [(f, d) for d in self.dtypes for f in FAMILIES if f in wanted and f not in onnx_families]
        return jobs + [(f, "fp32") for f in onnx_families if f in wanted]


# ---------------------------------------------------------------------------------------------
# Worker side (runs in a fresh spawned process per (family, dtype))


def _status_kb(field_name: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field_name + ":"):
                return int(line.split()[1])
    raise RuntimeError(f"{field_name} not in /proc/self/status")


class _Memory:
    """Peak memory of one measurement, relative to the process before any model was built."""

    def __init__(self, device):
        self.cuda = device.type == "cuda"
        self.proc = os.path.exists("/proc/self/clear_refs")
        self.method = (
            "torch.cuda.max_memory_allocated"
            if self.cuda
            else "VmHWM - VmRSS before build (clear_refs reset)"
            if self.proc
            else "ru_maxrss - VmRSS before build (monotone: an upper bound)"
        )
        self.base_kb = 0 if self.cuda else self._rss_kb()

    def _rss_kb(self) -> int:
        if self.proc:
            return _status_kb("VmRSS")
        import resource  # lazy: Unix-only stdlib module, reached only where /proc is absent

        scale = 1 if sys.platform.startswith("linux") else 1 / 1024  # macOS reports bytes
        return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * scale)

    def reset(self) -> None:
        import torch  # lazy: heavy dependency (torch)

        if self.cuda:
            torch.cuda.reset_peak_memory_stats()
        elif self.proc:
            with open("/proc/self/clear_refs", "w") as f:
                f.write("5")  # resets VmHWM to the current RSS

    def peak_mb(self) -> float:
        import torch  # lazy: heavy dependency (torch)

        if self.cuda:
            return torch.cuda.max_memory_allocated() / 2**20
        peak = _status_kb("VmHWM") if self.proc else self._rss_kb()
        return (peak - self.base_kb) / 1024


def _time_interleaved(measures: list[_Measure], warmup: int, repeats: int, sync, memory: _Memory, desc: str):
    """Time every measure round-robin (one call of each per round), so the rows of a job share the
    machine's load; per call: setup, reset the memory mark, timed call, teardown."""

    wall = {id(m): [] for m in measures}
    cpu = {id(m): [] for m in measures}
    peak = dict.fromkeys(wall, 0.0)
    loads = {id(m): [] for m in measures}
    with tqdm(total=(warmup + repeats) * len(measures), desc=desc, leave=False, file=sys.stderr) as bar:
        for i in range(warmup + repeats):
            for m in measures:
                if m.setup:
                    m.setup()
                try:
                    memory.reset()
                    sync()
                    with Timer() as t:
                        m.fn()
                        sync()
                    peak[id(m)] = max(peak[id(m)], memory.peak_mb())
                finally:
                    if m.teardown:
                        m.teardown()
                if i >= warmup:
                    wall[id(m)].append(t.seconds * 1000.0)
                    cpu[id(m)].append(t.cpu_seconds * 1000.0)
                    loads[id(m)].append(load_1min())
                bar.update()
    stats = []
    for m in measures:
        samples = wall[id(m)]
        stats.append(
            {
                **{
                    f"{k}_ms": v
                    for k, v in sample_stats(samples, "median", "p90", "mean", "min", "max").items()
                },
                "cpu_median_ms": statistics.median(cpu[id(m)]),  # process CPU time: less load-sensitive
                "samples_ms": [round(x, 3) for x in samples],
                "peak_mem_mb": round(peak[id(m)], 1),
                "loadavg_1min": [round(min(loads[id(m)]), 2), round(max(loads[id(m)]), 2)],
            }
        )
    return stats


def _worker(config_dict: dict, family: str, dtype_name: str, conn) -> None:
    """One (family, dtype) job in a fresh process: build, measure, send the records back."""
    try:
        os.environ.setdefault("HF_HUB_OFFLINE", "1")
        import torch  # lazy: heavy dependency (torch)

        import robot_dift.encoders  # noqa: F401  (imports counted in the memory base)
        import robot_dift.policy.policy  # noqa: F401

        config = LatencyConfig(**config_dict)
        if config.threads:
            torch.set_num_threads(config.threads)
        device = torch.device("cuda" if config.device == "cuda" else "cpu")
        resolved = resolve_precision(dtype_name, device, prefer="bf16", what="dtype")
        dtype_name, dtype = resolved.resolved, resolve_dtype(resolved.resolved, device)
        memory = _Memory(device)
        notes: list[str] = []
        build_start = time.perf_counter()
        measures = [
            m for m in _BUILDERS[family](config, dtype_name, dtype, device, notes) if m.model in config.models
        ]
        build_s = time.perf_counter() - build_start
        sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
        records = []
        with torch.inference_mode():
            all_stats = _time_interleaved(
                measures, config.warmup, config.repeats, sync, memory, f"{family} {dtype_name}"
            )
            for m, stats in zip(measures, all_stats, strict=True):
                records.append(
                    {
                        "model": m.model,
                        "views": m.views,
                        "dtype": dtype_name,
                        # bf16 on a CPU without AVX512-BF16/AMX is emulated: such rows do not say what
                        # the model costs where bf16 is native
                        "emulated_bf16": resolved.emulated,
                        "cpu_capability": torch.backends.cpu.get_cpu_capability()
                        if device.type == "cpu"
                        else None,
                        **{k: round(v, 3) if isinstance(v, float) else v for k, v in stats.items()},
                        "weights_mb": round(_module_mb(*m.modules), 1),
                        "images_per_call": m.images_per_call,
                        "image_size": m.image_size,
                        "description": MODELS[m.model][1],
                        "repeats": config.repeats,
                        "warmup": config.warmup,
                    }
                )
        conn.send(
            {
                "records": records,
                "job": {
                    "family": family,
                    "dtype": dtype_name,
                    "build_s": round(build_s, 1),
                    "notes": notes,
                    "threads": torch.get_num_threads(),
                    "memory_method": memory.method,
                },
            }
        )
    except BaseException:  # report any failure (incl. KeyboardInterrupt) to the parent, then exit non-zero
        conn.send({"error": traceback.format_exc()})
        raise
    finally:
        conn.close()


# ---------------------------------------------------------------------------------------------
# Parent side


def _run_job(config: LatencyConfig, family: str, dtype: str) -> dict:
    ctx = mp.get_context("spawn")
    recv, send = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_worker, args=(asdict(config), family, dtype, send), daemon=True)
    proc.start()
    send.close()
    try:
        result = recv.recv()
    except EOFError:
        result = None
    proc.join()
    if result is None:
        raise RuntimeError(
            f"latency worker {family}/{dtype} died with exit code {proc.exitcode} before reporting "
            "(killed for memory? the paper preset needs ~6 GB per fp32 job)"
        )
    if "error" in result:
        raise RuntimeError(f"latency worker {family}/{dtype} failed:\n{result['error']}")
    return result


def _environment(config: LatencyConfig) -> dict:
    import torch  # lazy: heavy dependency (torch)

    env = {
        **describe_machine("python", "torch", "platform", "cpu_count", "cpu_capability", "native_bf16"),
        "device": config.device,
        "loadavg_at_start": load_average(2),
    }
    if config.device == "cuda":
        env["gpu"] = torch.cuda.get_device_name(0)
    else:
        env["cpu"] = cpu_model()
    return env


def add_ratios(records: list[dict]) -> None:
    """ratio_to_dinov2 (same views, dtype) for every backbone row; ratio_to_naive for Robot-DIFT rows."""
    index = {(r["model"], r["views"], r["dtype"]): r for r in records}
    for r in records:
        key = (r["views"], r["dtype"])
        dino = index.get(("dinov2_b14", *key))
        naive = index.get(("robot_dift_naive", *key))
        backbone_row = r["model"] not in NOT_BACKBONE
        for suffix, stat in (("", "median_ms"), ("_cpu", "cpu_median_ms")):
            r["ratio_to_dinov2" + suffix] = round(r[stat] / dino[stat], 3) if dino and backbone_row else None
            robot = r["model"].startswith("robot_dift")
            r["ratio_to_naive" + suffix] = round(r[stat] / naive[stat], 3) if naive and robot else None


def best_of(records: list[dict]) -> list[dict]:
    """Best against best: for each model (an ONNX Runtime row counts as its torch model, SAME_MODEL_AS)
    and view count, its fastest row over runtimes and precisions measured in this run, and that
    median divided by DINOv2-B's fastest at the same views. Emulated bf16 rows take part (they are
    what that precision costs on this CPU) and are flagged."""
    best: dict[tuple[str, int], dict] = {}
    for r in records:
        if r["views"] is None:
            continue
        model = SAME_MODEL_AS.get(r["model"], r["model"])
        key = (model, r["views"])
        if key not in best or r["median_ms"] < best[key]["median_ms"]:
            best[key] = {
                "model": model,
                "views": r["views"],
                "best_row": r["model"],
                "runtime": "onnxruntime" if r["model"] in ONNX_MODELS else "torch",
                "dtype": r["dtype"],
                "emulated_bf16": bool(r.get("emulated_bf16")),
                "median_ms": r["median_ms"],
                "rows_compared": 0,
            }
        best[key]["rows_compared"] += 1
    out = sorted(best.values(), key=lambda b: (b["views"], list(MODELS).index(b["model"])))
    for b in out:
        dino = best.get(("dinov2_b14", b["views"]))
        backbone = b["model"] not in NOT_BACKBONE
        b["ratio_to_dinov2_best"] = (
            round(b["median_ms"] / dino["median_ms"], 3) if dino and backbone else None
        )
        b["dinov2_best_row"] = f"{dino['best_row']} {dino['dtype']}" if dino and backbone else None
    return out


def optimisation_summary(records: list[dict]) -> list[dict]:
    """What each optimisation bought: (what, views, dtype, without_ms, with_ms, speedup)."""
    index = {(r["model"], r["views"], r["dtype"]): r for r in records}
    pairs = [
        ("truncation after us8", "robot_dift_full_unet", "robot_dift"),
        ("text embeddings cached", "robot_dift_no_text_cache", "robot_dift"),
        ("cast once instead of autocast per call", "robot_dift_autocast", "robot_dift"),
        ("all three (naive -> fast path)", "robot_dift_naive", "robot_dift"),
        ("history reuse (1 of To frames embedded)", "policy_chunk", "policy_chunk_session"),
    ]
    views = sorted({r["views"] for r in records if r["views"] is not None})
    dtypes = list(dict.fromkeys(r["dtype"] for r in records))
    combos = [(what, (slow, v, d), (fast, v, d)) for what, slow, fast in pairs for d in dtypes for v in views]
    combos += [("bf16 instead of fp32", ("robot_dift", v, "fp32"), ("robot_dift", v, "bf16")) for v in views]
    out = []
    for what, slow_key, fast_key in combos:
        a, b = index.get(slow_key), index.get(fast_key)
        if a and b:
            out.append(
                {
                    "what": what,
                    "views": fast_key[1],
                    "dtype": fast_key[2],
                    "without_ms": a["median_ms"],
                    "with_ms": b["median_ms"],
                    "speedup": round(a["median_ms"] / b["median_ms"], 2),
                    "speedup_cpu": round(a["cpu_median_ms"] / b["cpu_median_ms"], 2),
                }
            )
    return out


def format_table(report: dict) -> str:
    cfg, env = report["config"], report["environment"]
    where = env.get("gpu") or env.get("cpu")
    lines = [
        f"latency, preset {cfg['preset']}, {where}, torch {env['torch']}, "
        f"{report['jobs'][0]['threads'] if report['jobs'] else '?'} threads, "
        f"{cfg['repeats']} repeats after {cfg['warmup']} warm-up",
        "",
        f"{'model':<26}{'views':>6}{'dtype':>6}{'median ms':>11}{'p90 ms':>10}{'CPU ms':>9}{'peak MB':>9}"
        f"{'x DINOv2':>9}{'x naive':>8}{'load':>11}  description",
        "-" * 139,
    ]

    def num(x, fmt):
        return format(x, fmt) if x is not None else "-"

    for r in report["records"]:
        load = "/".join(f"{x:.1f}" for x in r["loadavg_1min"])
        lines.append(
            f"{r['model']:<26}{num(r['views'], 'd'):>6}{r['dtype'] + ('*' if r.get('emulated_bf16') else ''):>6}"
            f"{r['median_ms']:>11.1f}{r['p90_ms']:>10.1f}"
            f"{r['cpu_median_ms']:>9.1f}"
            f"{r['peak_mem_mb']:>9.0f}{num(r['ratio_to_dinov2'], '.2f'):>9}{num(r['ratio_to_naive'], '.2f'):>8}"
            f"{load:>11}  {r['description']}"
        )
    if report.get("best_against_best"):
        lines += [
            "",
            "best against best (each model's fastest runtime and precision in this run / DINOv2-B's fastest):",
            f"  {'model':<26}{'views':>6}  {'best row':<30}{'median ms':>10}{'x DINOv2 best':>15}",
        ]
        for b in report["best_against_best"]:
            row = f"{b['best_row']} {b['dtype']}{'*' if b['emulated_bf16'] else ''} ({b['runtime']})"
            lines.append(
                f"  {b['model']:<26}{b['views']:>6}  {row:<30}{b['median_ms']:>10.1f}"
                f"{num(b['ratio_to_dinov2_best'], '.2f'):>15}"
            )
    if report["summary"]:
        lines += ["", "what each optimisation bought (median ms without -> with):"]
        for s in report["summary"]:
            lines.append(
                f"  {s['what']:<42} {s['views']} view(s) {s['dtype']}: {s['without_ms']:.1f} -> {s['with_ms']:.1f} "
                f"({s['speedup']:.2f}x; CPU time {s['speedup_cpu']:.2f}x)"
            )
    if any(r.get("emulated_bf16") for r in report["records"]):
        caps = sorted({str(r.get("cpu_capability")) for r in report["records"] if r.get("emulated_bf16")})
        lines += ["", f"* bf16 emulated: this CPU ({', '.join(caps)}) has no AVX512-BF16/AMX, so these rows are not "
                  "what bf16 costs where it is native"]  # fmt: skip
    lines += ["", "weights / notes:"]
    for job in report["jobs"]:
        lines.append(
            f"  {job['family']}/{job['dtype']}: built in {job['build_s']} s; " + "; ".join(job["notes"])
        )
    lines.append(f"  peak memory: {report['jobs'][0]['memory_method'] if report['jobs'] else '-'}")
    lines.append(
        "  paper (Table 1, GPU): Robot-DIFT 68 ms, DINOv2 30, CLIP 19, SigLIP 59, DIFT 66 -> 68/30 = 2.27x DINOv2"
    )
    return "\n".join(lines)


def run_benchmark(config: LatencyConfig, out: Path | None = None, resume: bool = True) -> dict:
    """Run every (family, dtype) job (each in a fresh process); returns the report."""
    import torch  # lazy: heavy dependency (torch)

    if config.device == "auto":
        config.device = "cuda" if torch.cuda.is_available() else "cpu"
    if config.device == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device cuda: no CUDA device is available")
    fingerprint = json.loads(json.dumps(asdict(config)))  # as it reads back from the partial file
    partial = out.with_name(out.name + ".partial.json") if out else None
    done: dict[str, dict] = {}
    if resume and partial and partial.is_file():
        saved = json.loads(partial.read_text())
        if saved.get("config") == fingerprint:
            done = saved["done"]
            print(f"resuming: {len(done)} job(s) already measured in {partial}", file=sys.stderr)
    environment = _environment(config)
    load = load_1min()
    if config.device == "cpu" and load is not None and load > 0.5 * (os.cpu_count() or 1):
        print(
            f"note: 1-min load average {load:.1f} on {os.cpu_count()} CPUs: timings will be noisy. Use --threads 1: "
            "multi-threaded torch on a busy CPU collapses (measured here: DINOv2-B 2 views 2609 ms with 2 "
            "threads vs 732 ms with 1), and with one thread the CPU-time column is the steadier figure",
            file=sys.stderr,
        )
    jobs = config.jobs()
    for family, dtype in tqdm(jobs, desc="latency jobs", file=sys.stderr):
        key = f"{family}/{dtype}"
        if key in done:
            continue
        done[key] = _run_job(config, family, dtype)
        if partial:
            write_json_atomic(partial, {"config": fingerprint, "done": done}, fsync=False)
    records = [r for family, dtype in jobs for r in done[f"{family}/{dtype}"]["records"]]
    order = {m: i for i, m in enumerate(MODELS)}
    records.sort(key=lambda r: (r["dtype"] != "fp32", r["views"] or 0, order[r["model"]]))
    add_ratios(records)
    environment["loadavg_at_end"] = load_average(2)
    report = {
        "config": fingerprint,
        "environment": environment,
        "records": records,
        "summary": optimisation_summary(records),
        "best_against_best": best_of(records),
        "jobs": [done[f"{f}/{d}"]["job"] for f, d in jobs],
        "paper_reference_ms": {"robot_dift": 68, "dinov2": 30, "clip": 19, "siglip": 59, "dift": 66},
    }
    return report


# ---------------------------------------------------------------------------------------------
# Command line


def _csv(kind: Callable[[str], Any], allowed: Sequence | None = None):
    def parse(text: str):
        try:
            values = tuple(kind(x) for x in text.split(",") if x)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a comma-separated list, got {text!r}") from None
        bad = [v for v in values if allowed is not None and v not in allowed]
        if bad or not values:
            raise argparse.ArgumentTypeError(
                f"{text!r}: {bad or 'empty'} not allowed; choose from {', '.join(map(str, allowed))}"
            )
        return values

    return parse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, type=Path, help="JSON file for the results (written atomically)")
    p.add_argument("--preset", choices=("tiny", "paper"), default="tiny", help="model sizes (default tiny)")
    p.add_argument(
        "--dtype",
        type=_csv(str, PRECISIONS),
        default=("fp32", "bf16"),
        help="precision(s), comma-separated: fp32, bf16, fp16 (CUDA only); default fp32,bf16",
    )
    p.add_argument(
        "--views", type=_csv(int, (1, 2)), default=(1, 2), help="camera views per call (default 1,2)"
    )
    p.add_argument("--repeats", type=int, default=None, help="timed calls per row (default 30 tiny, 5 paper)")
    p.add_argument(
        "--warmup", type=int, default=None, help="untimed calls before them (default 3 tiny, 1 paper)"
    )
    p.add_argument(
        "--models",
        type=_csv(str, tuple(MODELS)),
        default=None,
        help="subset of rows, comma-separated (default all; the ONNX Runtime rows when onnxruntime is "
        "installed): " + ", ".join(MODELS),
    )
    p.add_argument(
        "--device", choices=("auto", "cpu", "cuda"), default="auto", help="default: cuda when available"
    )
    p.add_argument(
        "--threads", type=int, default=None, help="torch threads per worker (default: torch's choice)"
    )
    p.add_argument(
        "--weights",
        choices=("auto", "random", "pretrained"),
        default="auto",
        help="paper preset: real weights when found locally (auto), always random from configs, or "
        "require real weights (default auto; latency does not depend on the weights)",
    )
    p.add_argument("--sd-source", default=None, help="SD2.1 diffusers folder or hub id (paper preset)")
    p.add_argument(
        "--latent-encoder-source",
        default=None,
        help="the robot_dift_tiny_latents row's AutoencoderTiny folder / hub id (madebyollin/taesd, a "
        "distill-latent-encoder output); default: TAESD's architecture with random weights",
    )
    p.add_argument(
        "--compile",
        action="store_true",
        help="torch.compile the Robot-DIFT fast path (compiles during warm-up: use --warmup 3; slower on CPU here)",
    )
    p.add_argument(
        "--cuda-graphs", action="store_true", help="with --compile: CUDA graphs (reduce-overhead), CUDA only"
    )
    p.add_argument("--no-resume", action="store_true", help="ignore OUT.partial.json from an interrupted run")


def run(args: argparse.Namespace) -> int:
    config = LatencyConfig(
        preset=args.preset,
        dtypes=args.dtype,
        views=args.views,
        repeats=args.repeats,
        warmup=args.warmup,
        models=args.models,
        device=args.device,
        threads=args.threads,
        weights=args.weights,
        sd_source=args.sd_source,
        latent_encoder_source=args.latent_encoder_source,
        compile=args.compile,
        cuda_graphs=args.cuda_graphs,
    )
    report = run_benchmark(config, args.out, resume=not args.no_resume)
    write_json_atomic(args.out, report, fsync=False)
    partial = args.out.with_name(args.out.name + ".partial.json")
    partial.unlink(missing_ok=True)
    print(format_table(report))
    print(f"wrote {args.out}")
    return 0


def register_cli(subparsers: argparse._SubParsersAction) -> None:
    """Adds `latency` to the bench command's subparsers (`robot-dift bench latency`)."""
    p = subparsers.add_parser(
        "latency",
        help="backbone / policy latency vs DINOv2, SigLIP, CLIP, raw DIFT",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_arguments(p)
    p.set_defaults(func=run)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m robot_dift.bench.latency",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
