"""What a Student costs where it is deployed: parameters, multiply-accumulates and peak activation
memory per frame, for robot-dift and robot-dift-s (and any Robot-DIFT family encoder) -> JSON + table.

    robot-dift bench student-cost --preset paper --out docs/measured/student_cost_paper.json
    robot-dift bench student-cost --preset tiny --out runs/bench/student_cost_tiny.json

These are the figures that decide an edge-GPU deployment and do not depend on the CPU they are taken
on: one frame through the deployed backbone (latent encoder, then the Student stopped after us8),
random weights at the preset's widths (cost does not depend on the weights), fp32.

- parameters: the Student U-Net's, and those its truncated forward touches (to us8);
- MACs: multiply-accumulates per frame counted by `torch.utils.flop_counter.FlopCounterMode` (FLOPs / 2),
  for the SD VAE encoder, the fast latent encoder (TAESD design) and the truncated Student;
- peak activation memory: the high-water mark of live tensor bytes created during the forward (weights
  and inputs excluded), tracked op by op with a TorchDispatchMode - what a GPU would hold beyond the
  weights at batch 1, without a GPU.
"""

from __future__ import annotations

import argparse
import sys
import time
import weakref
from collections.abc import Callable
from typing import Any

from robot_dift.bench.harness import bench_main, describe_machine, load_average
from robot_dift.io_utils import write_json_atomic, write_text_atomic

ENCODERS = ("robot-dift", "robot-dift-s")


class LiveBytes:
    """Peak bytes of tensors created inside the context and still alive (a TorchDispatchMode)."""

    def __init__(self) -> None:
        import torch  # lazy: heavy (torch)
        from torch.utils._python_dispatch import TorchDispatchMode
        from torch.utils._pytree import tree_leaves

        tracker = self

        class _Mode(TorchDispatchMode):
            def __torch_dispatch__(self, func, types, args=(), kwargs=None):
                out = func(*args, **(kwargs or {}))
                inputs = {id(t) for t in tree_leaves((args, kwargs or {})) if isinstance(t, torch.Tensor)}
                tracker._track(out, inputs)
                return out

        self.mode, self.live, self.peak, self._seen = _Mode(), 0, 0, {}

    def _track(self, out: Any, inputs: set[int]) -> None:
        """Count each new, non-view output tensor until it is freed (works on the meta device too:
        sizes need no data). In-place and out= results (an input returned) and views are not new."""
        import torch  # lazy: heavy (torch)

        tensors = out if isinstance(out, (tuple, list)) else [out]
        for t in tensors:
            if not isinstance(t, torch.Tensor) or id(t) in inputs or t._base is not None:
                continue
            key, nbytes = id(t), t.untyped_storage().nbytes()
            if key in self._seen or nbytes == 0:
                continue
            self._seen[key] = nbytes
            self.live += nbytes
            self.peak = max(self.peak, self.live)
            weakref.finalize(t, self._free, key)

    def _free(self, key: int) -> None:
        self.live -= self._seen.pop(key, 0)

    def __enter__(self) -> LiveBytes:
        self.mode.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        self.mode.__exit__(*exc)


def _macs(fn: Callable[[], Any]) -> int:
    """Multiply-accumulates of `fn()`; attention through SDPA's math path, whose matmuls the counter
    sees on every device (a fused CPU kernel would go uncounted)."""
    from torch.nn.attention import SDPBackend, sdpa_kernel  # lazy: heavy (torch)
    from torch.utils.flop_counter import FlopCounterMode

    with sdpa_kernel(SDPBackend.MATH), FlopCounterMode(display=False) as counter:
        fn()
    return int(counter.get_total_flops()) // 2


def _peak_mb(fn: Callable[[], Any]) -> float:
    """Peak live activation MB of `fn()`, attention through the math path (its scores materialised:
    an upper bound of what a flash-attention GPU kernel holds)."""
    from torch.nn.attention import SDPBackend, sdpa_kernel  # lazy: heavy (torch)

    with sdpa_kernel(SDPBackend.MATH), LiveBytes() as tracker:
        fn()
    return tracker.peak / 2**20


def measure(encoder_name: str, preset: str, seed: int = 0, device: str = "cpu") -> dict[str, Any]:
    """One encoder's figures for one 1-frame forward at the preset's image size. device "meta" builds
    and runs it without memory or compute (the figures need only shapes): how the paper widths are
    measured on a small machine; "cpu" runs it for real (the tests check that both agree)."""
    import torch  # lazy: heavy (torch)

    from robot_dift.backbone.latents import TinyLatentEncoder, tiny_autoencoder_for
    from robot_dift.backbone.sd import build_random_sd_components, build_tiny_components
    from robot_dift.backbone.unet_maps import unet_tap_modules
    from robot_dift.encoders import get_spec
    from robot_dift.encoders.latent_diffusion import default_input_size
    from robot_dift.encoders.robot_dift import RobotDiftEncoder

    torch.manual_seed(seed)
    spec = get_spec(encoder_name)
    with torch.device(device):  # from configs (random weights): the same path on meta and on the CPU
        config = spec.config(preset, source=None)
        components = build_tiny_components(seed) if preset == "tiny" else build_random_sd_components()
        encoder = RobotDiftEncoder(components, config, default_input_size(config, components)).to(device)
    encoder.drop_teacher()  # deployment: no Teacher
    encoder.eval().requires_grad_(False)
    size = encoder.input_size
    images = torch.rand(1, 3, size, size, device=device)
    maps = encoder.default_maps
    unet = encoder.student.unet
    deepest = max(maps, key=list(unet_tap_modules(unet)).index)
    with torch.no_grad():
        z0 = encoder.encode_inputs(images)
        text = encoder.text_embeddings(["press the button"], 1)
        student = lambda: encoder.student(z0, text, maps)  # noqa: E731
        vae = lambda: encoder.latents(images, "0_1")  # noqa: E731
        with torch.device(device):
            tiny = TinyLatentEncoder(tiny_autoencoder_for(encoder.latents.vae, seed=seed)).to(device).eval()
        fast = lambda: tiny(images, "0_1")  # noqa: E731
        touched = set()
        hooks = [m.register_forward_hook(lambda m, i, o: touched.add(id(m))) for m in unet.modules()]
        student()
        for h in hooks:
            h.remove()
        used = sum(p.numel() for m in unet.modules() if id(m) in touched for p in m.parameters(recurse=False))
        row = {
            "encoder": encoder_name,
            "preset": preset,
            "device": device,
            "image_size": size,
            "latent": list(z0.shape[1:]),
            "maps": list(maps),
            "stops_after": deepest,
            "student_params_m": round(sum(p.numel() for p in unet.parameters()) / 1e6, 1),
            "student_params_used_m": round(used / 1e6, 1),
            "gmacs_per_frame": {
                "student_to_" + deepest: round(_macs(student) / 1e9, 3),
                "sd_vae_encoder": round(_macs(vae) / 1e9, 3),
                "tiny_latent_encoder": round(_macs(fast) / 1e9, 3),
            },
            "peak_activation_mb": {
                "student_to_" + deepest: round(_peak_mb(student), 1),
                "sd_vae_encoder": round(_peak_mb(vae), 1),
                "tiny_latent_encoder": round(_peak_mb(fast), 1),
            },
        }
    return row


def run(preset: str, encoders: tuple[str, ...] = ENCODERS, device: str = "cpu") -> dict[str, Any]:
    start = time.perf_counter()
    rows = [measure(name, preset, device=device) for name in encoders]
    by = {r["encoder"]: r for r in rows}
    ratios = {}
    if {"robot-dift", "robot-dift-s"} <= set(by):
        full, small = by["robot-dift"], by["robot-dift-s"]
        key = next(iter(full["gmacs_per_frame"]))
        key_s = next(iter(small["gmacs_per_frame"]))
        ratios = {
            "student_params": round(small["student_params_m"] / full["student_params_m"], 3),
            "student_macs": round(small["gmacs_per_frame"][key_s] / full["gmacs_per_frame"][key], 3),
            "student_peak_activation": round(
                small["peak_activation_mb"][key_s] / full["peak_activation_mb"][key], 3
            ),
        }
    return {
        "benchmark": "student-cost",
        "preset": preset,
        "rows": rows,
        "robot_dift_s_over_robot_dift": ratios,
        "environment": {**describe_machine("torch", "cpu", "cpu_capability"), "loadavg": load_average(2)},
        "wall_s": round(time.perf_counter() - start, 1),
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
    }


def format_table(report: dict[str, Any]) -> str:
    lines = [
        f"student cost, preset {report['preset']}, 1 frame, fp32, random weights (independent of the CPU)",
        f"{'encoder':<14}{'params M':>9}{'used M':>8}{'GMACs Student':>15}{'GMACs VAE':>11}{'GMACs tiny':>11}"
        f"{'act MB Student':>16}{'act MB VAE':>12}{'act MB tiny':>12}",
    ]
    for r in report["rows"]:
        g, a = list(r["gmacs_per_frame"].values()), list(r["peak_activation_mb"].values())
        lines.append(
            f"{r['encoder']:<14}{r['student_params_m']:>9.1f}{r['student_params_used_m']:>8.1f}{g[0]:>15.3f}"
            f"{g[1]:>11.3f}{g[2]:>11.3f}{a[0]:>16.1f}{a[1]:>12.1f}{a[2]:>12.1f}"
        )
    if report["robot_dift_s_over_robot_dift"]:
        lines.append("robot-dift-s / robot-dift: " + ", ".join(
            f"{k} {v:.2f}x" for k, v in report["robot_dift_s_over_robot_dift"].items()))  # fmt: skip
    return "\n".join(lines)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", choices=("tiny", "paper"), default="tiny", help="model widths (default tiny)")
    p.add_argument(
        "--encoders", default=",".join(ENCODERS), help="comma-separated Robot-DIFT family encoders"
    )
    p.add_argument("--out", help="JSON path (a .md table is written beside it)")
    p.add_argument(
        "--device",
        choices=("meta", "cpu"),
        default="meta",
        help="meta (default): shapes only, no weights in memory (paper widths on a small machine); cpu: run it",
    )


def run_cli(args: argparse.Namespace) -> int:
    encoders = tuple(e for e in args.encoders.split(",") if e)
    bad = [e for e in encoders if e not in ENCODERS]
    if bad or not encoders:
        raise SystemExit(f"robot-dift bench student-cost: --encoders {args.encoders!r}: each must be one of "
                         f"{', '.join(ENCODERS)}")  # fmt: skip
    report = run(args.preset, encoders, args.device)
    table = format_table(report)
    print(table)
    if args.out:
        write_json_atomic(args.out, report)
        md = f"`robot-dift bench student-cost --preset {args.preset} --device {args.device} --out {args.out}`\n\n```\n{table}\n```\n"
        write_text_atomic(str(args.out).removesuffix(".json") + ".md", md)
        print(f"wrote {args.out}", file=sys.stderr)
    return 0


def register_cli(subparsers) -> None:
    p = subparsers.add_parser(
        "student-cost",
        help="parameters, MACs and peak activation memory per frame of robot-dift and robot-dift-s",
        description=__doc__.split("\n\n")[0],
    )
    add_arguments(p)
    p.set_defaults(func=run_cli)


def main(argv: list[str] | None = None) -> int:
    return bench_main("student-cost", argv)


if __name__ == "__main__":
    raise SystemExit(main())
