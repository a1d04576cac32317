"""The tiny teacher VAE's encoder in fp32 and in bf16 autocast on this CPU, and what "auto" picks.

    .venv/bin/python docs/measured/precision_cpu.py --out docs/measured/precision_cpu.json

One thread, batch 64 frames of 64 px, random-weight `build_tiny_components` VAE (the teacher's
architecture), median of --repeats timed calls after one warm-up. Writes JSON with the CPU's model and
capability, the load, both timings and their ratio.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import torch

from robot_dift.precision import cpu_capability, resolve_precision
from robot_dift.teacher.diffusion import VAE_PREFERS, autocast


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--batch", type=int, default=64)
    args = ap.parse_args()
    torch.set_num_threads(1)
    from robot_dift.backbone.sd import build_tiny_components

    vae = build_tiny_components(0, vae_config={"sample_size": 64}).vae.eval().requires_grad_(False)
    x = torch.rand(args.batch, 3, 64, 64) * 2 - 1
    ms = {}
    for name in ("fp32", "bf16"):
        with torch.no_grad(), autocast(name):
            vae.encode(x)  # warm-up
            times = []
            for _ in range(args.repeats):
                t = time.perf_counter()
                vae.encode(x)
                times.append(time.perf_counter() - t)
        ms[name] = 1000 * sorted(times)[len(times) // 2] / args.batch
    auto = resolve_precision("auto", "cpu", prefer=VAE_PREFERS, what="vae_precision")
    report = {
        "what": f"tiny teacher VAE encoder, ms per 64 px frame (batch {args.batch}, 1 thread, median)",
        "command": f"python docs/measured/precision_cpu.py --out {args.out} --repeats {args.repeats} --batch {args.batch}",
        "machine": cpu_capability(),
        "loadavg": [round(v, 2) for v in os.getloadavg()],
        "ms_per_frame": {k: round(v, 1) for k, v in ms.items()},
        "bf16_over_fp32": round(ms["bf16"] / ms["fp32"], 2),
        "auto_resolves_to": auto.resolved,
        "auto_reason": auto.reason,
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
    }
    with open(args.out + ".tmp", "w") as f:
        json.dump(report, f, indent=2)
    os.replace(args.out + ".tmp", args.out)
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
