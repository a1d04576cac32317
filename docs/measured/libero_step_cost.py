"""Cost of LIBERO-10 on this machine through the project's adapter (construction, reset, steps).

    .venv/bin/python docs/measured/libero_step_cost.py [task index] [size ...] > docs/measured/libero_step_cost.json
"""

import json
import os
import platform
import sys
import time

from robot_dift.sim.base import EnvConfig
from robot_dift.sim.libero_env import NOOP_ACTION
from robot_dift.sim.registry import make_env
from robot_dift.sim.suites import LIBERO10_TASKS

task = LIBERO10_TASKS[int(sys.argv[1]) if len(sys.argv) > 1 else 0]
sizes = [int(s) for s in sys.argv[2:]] or [64, 128]
rows = []
load_start = os.getloadavg()
for size in sizes:
    t = time.perf_counter()
    env = make_env(EnvConfig(task, image_size=size, split="eval"))
    construct = time.perf_counter() - t
    t = time.perf_counter()
    env.reset(options={"episode": 0})
    reset = time.perf_counter() - t
    timings = {}
    for mode, render in (("rendered", True), ("not_rendered", False)):
        env.set_render(render)
        t = time.perf_counter()
        for _ in range(20):
            env.step(NOOP_ACTION)
        timings[mode] = (time.perf_counter() - t) / 20
    env.close()
    rows.append(
        {
            "size": size,
            "construct_s": round(construct, 2),
            "reset_s": round(reset, 2),
            "step_rendered_s": round(timings["rendered"], 4),
            "step_not_rendered_s": round(timings["not_rendered"], 4),
        }
    )
    print(rows[-1], file=sys.stderr, flush=True)
print(
    json.dumps(
        {
            "task": task,
            "cameras": ["agentview", "robot0_eye_in_hand"],
            "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
            "machine": platform.processor() or platform.machine(),
            "load_start": load_start,
            "load_end": os.getloadavg(),
            "rows": rows,
        },
        indent=2,
    )
)
