"""Closed loop through the server: a simulator episode whose actions come from a `PolicyClient`.

This is the robot side of a deployment, with a simulator standing in for the robot: every control
step the env observation is turned into a request (`env_request`), the `ActionChunkBroker` returns
this step's action (re-planning every Ta steps), and the env steps. It is what
examples/serve_metaworld.py runs, and what the loopback test checks.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from robot_dift.serve.client import ActionChunkBroker


def env_request(obs: dict[str, Any], metadata: dict[str, Any]) -> dict[str, Any]:
    """A simulator observation ({"images", "state", "instruction"}, robot_dift.sim.base) -> a request."""
    cams = metadata["camera_names"]
    missing = [c for c in cams if c not in obs["images"]]
    if missing:
        raise ValueError(
            f"the env renders cameras {sorted(obs['images'])}, but the served policy needs {cams}: "
            f"build the env with cameras={tuple(cams)}"
        )
    request: dict[str, Any] = {"images": {c: obs["images"][c] for c in cams}, "prompt": obs["instruction"]}
    if metadata["use_state"]:
        request["state"] = np.asarray(obs["state"], dtype=np.float32)
    return request


@dataclass
class RemoteEpisode:
    success: bool
    steps: int  # env steps taken
    first_success_step: int | None
    plans: int  # inference requests (re-plans)
    return_: float
    plan_latency_ms: list[float]  # client-side round trip of each re-planning step
    server_infer_ms: list[float]

    def summary(self) -> dict[str, Any]:
        out = asdict(self)
        lat = out.pop("plan_latency_ms")
        infer = out.pop("server_infer_ms")
        out["plan_latency_ms_p50"] = float(np.median(lat)) if lat else None
        out["server_infer_ms_p50"] = float(np.median(infer)) if infer else None
        return out


def run_remote_episode(
    env: Any, broker: ActionChunkBroker, episode: int, max_steps: int, stop_on_success: bool = True
) -> RemoteEpisode:
    """One episode of `env` (a robot_dift.sim adapter) driven by the served policy via `broker`."""
    metadata = broker.client.get_server_metadata()
    obs, _ = env.reset(options={"episode": episode})
    broker.reset()
    plans_at_start = broker.n_plans
    total, success, first_success = 0.0, False, None
    latencies: list[float] = []
    infer_ms: list[float] = []
    steps = 0
    for steps in range(1, max_steps + 1):
        plans_before = broker.n_plans
        t0 = time.perf_counter()
        reply = broker.infer(env_request(obs, metadata))
        if broker.n_plans > plans_before:
            latencies.append((time.perf_counter() - t0) * 1000)
            infer_ms.append(float(reply["server_timing"]["infer_ms"]))
        obs, reward, terminated, truncated, info = env.step(reply["actions"])
        total += reward
        if info["success"] and first_success is None:
            first_success = steps
        success = success or bool(info["success"])
        if terminated or truncated or (success and stop_on_success):
            break
    return RemoteEpisode(
        success, steps, first_success, broker.n_plans - plans_at_start, total, latencies, infer_ms
    )
