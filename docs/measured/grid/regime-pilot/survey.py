"""Candidate target tasks for the regime pilot: how far the task's objects and goal move between layouts,
and how often the scripted expert succeeds within the grid's 250-step cap (render off)."""
import json, sys, time
import numpy as np
from robot_dift.sim.base import EnvConfig
from robot_dift.sim.metaworld_env import MetaWorldEnv
tasks = sys.argv[1].split(",")
n = int(sys.argv[2])
out = {}
for task in tasks:
    t0 = time.time()
    env = MetaWorldEnv(EnvConfig(task, split="train", max_steps=250, render_images=False, image_size=64))
    objs, goals, succ, steps = [], [], 0, []
    for ep in range(n):
        obs, info = env.reset(options={"episode": ep})
        o, g = env.object_and_goal(); objs.append(o); goals.append(g)
        for s in range(250):
            obs, r, term, trunc, info = env.step(env.expert_action())
            if info["success"]:
                succ += 1; steps.append(s + 1); break
    env.close()
    objs, goals = np.array(objs), np.array(goals)
    out[task] = {"expert_success": succ / n, "median_steps": float(np.median(steps)) if steps else None,
                 "object_xyz_std_cm": (objs.std(0) * 100).round(1).tolist(), "goal_xyz_std_cm": (goals.std(0) * 100).round(1).tolist(),
                 "object_range_cm": ((objs.max(0) - objs.min(0)) * 100).round(1).tolist(), "s": round(time.time() - t0, 1)}
    print(task, json.dumps(out[task]), flush=True)
json.dump(out, open("/tmp/survey/survey.json", "w"), indent=1)
