"""Per-frame embedding cost of the quickstart policy (process CPU time, 1 thread): fp32 / bf16, contiguous /
channels_last, 2 and 16 frames of 2 views. Run from the repository root; prints one line per variant."""
import time, torch, copy
from robot_dift.policy import load_policy
from robot_dift.policy.inference import prepare_for_inference
torch.set_num_threads(1)
def bench(policy, n, reps=8):
    imgs = torch.randint(0, 256, (n, len(policy.camera_names), 3, 64, 64), dtype=torch.uint8)
    x = imgs
    tasks = ["press the button"] * n
    with torch.inference_mode():
        policy.encode_frames(x, tasks)
        ts = []
        for _ in range(reps):
            t = time.process_time(); policy.encode_frames(x, tasks); ts.append(time.process_time() - t)
    ts.sort(); return 1000 * ts[len(ts)//2]
for dt in ("fp32", "bf16"):
    for cl in (False, True):
        p = prepare_for_inference(load_policy("runs/quickstart/stage2/policy"), dtype=dt)
        if cl:
            p.encoder.to(memory_format=torch.channels_last)
        print(dt, "channels_last" if cl else "contiguous", {n: round(bench(p, n), 1) for n in (2, 16)}, flush=True)
