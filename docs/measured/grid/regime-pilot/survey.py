"""Candidate target tasks for the regime pilot: how far the task's objects and goal move between layouts,
and how often the scripted expert succeeds within the grid's 250-step cap (render off).

    python survey.py button-press-v3,faucet-open-v3,... 10     # -> survey.json (tasks, layouts per task)
"""

import json
import sys
import time

import numpy as np

from robot_dift.sim.base import EnvConfig
from robot_dift.sim.metaworld_env import MetaWorldEnv

MAX_STEPS = 250  # the grid's evaluation cap


def survey(task: str, layouts: int) -> dict:
    start = time.time()
    env = MetaWorldEnv(
        EnvConfig(task, split="train", max_steps=MAX_STEPS, render_images=False, image_size=64)
    )
    objects, goals, steps = [], [], []
    for episode in range(layouts):
        env.reset(options={"episode": episode})
        obj, goal = env.object_and_goal()
        objects.append(obj)
        goals.append(goal)
        for step in range(MAX_STEPS):
            _, _, _, _, info = env.step(env.expert_action())
            if info["success"]:
                steps.append(step + 1)
                break
    env.close()
    objects, goals = np.array(objects), np.array(goals)
    return {
        "expert_success": len(steps) / layouts,
        "median_steps": float(np.median(steps)) if steps else None,
        "object_xyz_std_cm": (objects.std(0) * 100).round(1).tolist(),
        "goal_xyz_std_cm": (goals.std(0) * 100).round(1).tolist(),
        "object_range_cm": ((objects.max(0) - objects.min(0)) * 100).round(1).tolist(),
        "s": round(time.time() - start, 1),
    }


def main(tasks: str, layouts: str) -> None:
    out = {}
    for task in tasks.split(","):
        out[task] = survey(task, int(layouts))
        print(task, json.dumps(out[task]), flush=True)
    with open("survey.json", "w") as f:
        json.dump(out, f, indent=1)


if __name__ == "__main__":
    main(*sys.argv[1:])
