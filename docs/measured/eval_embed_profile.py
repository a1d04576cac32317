"""Per-frame embedding cost of the quickstart policy (process CPU time, 1 thread): fp32 / bf16, contiguous /
channels_last, 2 and 16 frames of 2 views. Run from the repository root; prints one line per variant.

    python docs/measured/eval_embed_profile.py        # needs runs/quickstart/stage2/policy
"""

import time

import torch

from robot_dift.policy import load_policy
from robot_dift.policy.inference import prepare_for_inference

torch.set_num_threads(1)


def bench(policy, n: int, reps: int = 8) -> float:
    """Median process-CPU ms of `encode_frames` on n frames (uint8, every camera)."""
    frames = torch.randint(0, 256, (n, len(policy.camera_names), 3, 64, 64), dtype=torch.uint8)
    tasks = ["press the button"] * n
    with torch.inference_mode():
        policy.encode_frames(frames, tasks)  # warm-up
        times = []
        for _ in range(reps):
            t = time.process_time()
            policy.encode_frames(frames, tasks)
            times.append(time.process_time() - t)
    times.sort()
    return 1000 * times[len(times) // 2]


for dtype in ("fp32", "bf16"):
    for channels_last in (False, True):
        policy = prepare_for_inference(load_policy("runs/quickstart/stage2/policy"), dtype=dtype)
        if channels_last:
            policy.encoder.to(memory_format=torch.channels_last)
        layout = "channels_last" if channels_last else "contiguous"
        print(dtype, layout, {n: round(bench(policy, n), 1) for n in (2, 16)}, flush=True)
