"""Closed-loop episodes, several at once: one policy call plans for every episode that needs a plan.

The loop is Diffusion Policy's, per episode: keep the last To observations (`ObservationHistory`:
the first one repeated to fill the window at the start), plan -> (H, Da), execute the executed
slice [To-1, To-1+Ta) (or its first `n_action_steps`), re-plan. An episode succeeds if
`info["success"]` is ever true within `max_steps` environment steps, and stops there.

Batching: a worker keeps up to `batch` episodes running (each in its own environment instance)
and, at every control step, runs the policy once for all episodes whose action queue is empty
(`plan_trajectories`), then steps every environment once. Each episode draws its sampling noise
from its own generator (`episode_generator_seed`), so an episode's actions do not depend on which
other episodes share its batch - up to the float rounding of a batched forward (~1e-6, see the
tests); its record is the same.

Rendering: a frame is only needed if it will be in the window at the next plan (the last To
frames before it), so with Ta = 8 and To = 2 six of every eight frames are never rendered (when
the simulator supports it, `env.set_render`); videos render every frame. A policy that declares it
reads no frames (`uses_frames` False: the oracle-state arm) gets none rendered: its environments
are built without a renderer (robot_dift.eval.rollout) and its history holds one black frame per
camera in their place, which such a policy never reads.

State: the env's proprioception (`obs["state"]`), followed by the observation keys the policy
declares in `state_obs` (oracle-state: `obs["object_state"]`, the objects' poses the env knows), in
the order its training data concatenated them (robot_dift.data.open_dataset_with_state).
"""

from __future__ import annotations

import hashlib
import time
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from robot_dift.eval.video import tile_views
from robot_dift.policy.history import ObservationHistory
from robot_dift.policy.inference import plan_trajectories


def episode_generator_seed(seed: int, task: str, episode: int) -> int:
    """Seed of the policy's sampling noise in one episode (independent of scheduling and batching)."""
    digest = hashlib.blake2b(f"policy-noise/{task}/{seed}/{episode}".encode(), digest_size=8).digest()
    return int.from_bytes(digest, "little") & 0x7FFF_FFFF_FFFF_FFFF


def policy_device(policy) -> torch.device:
    device = getattr(policy, "device", None)
    if device is not None:
        return torch.device(device)
    if isinstance(policy, torch.nn.Module):
        for tensor in (*policy.parameters(), *policy.buffers()):
            return tensor.device
    return torch.device("cpu")


def check_trajectory(traj: torch.Tensor, start: int, n_exec: int, action_dim: int) -> np.ndarray:
    """(H, Da) -> the executed (n_exec, Da) float actions, or a clear error."""
    shape = tuple(traj.shape)
    if len(shape) != 2 or shape[0] < start + n_exec or shape[1] != action_dim:
        raise ValueError(
            f"the policy planned shape {shape} per episode; expected (H >= {start + n_exec}, {action_dim}) "
            f"for this environment"
        )
    actions = traj[start : start + n_exec].detach().float().cpu().numpy()  # (n_exec, Da)
    if not np.all(np.isfinite(actions)):
        raise ValueError(f"the policy returned non-finite actions: {actions}")
    return actions


@dataclass(frozen=True)
class EpisodeSettings:
    seed: int
    max_steps: Callable[[str], int]  # per task
    n_action_steps: int | None  # actions executed per plan; None: the policy's Ta
    render_all: bool = False  # render every frame (the unoptimised path; videos always do)


@dataclass(eq=False)
class _Run:
    task: str
    episode: int
    env: Any
    history: ObservationHistory
    generator: torch.Generator
    max_steps: int
    record_video: bool
    layout: Any = None
    queue: deque = field(default_factory=deque)
    steps: int = 0
    calls: int = 0
    first_success: int | None = None
    frames: list = field(default_factory=list)
    start: float = field(default_factory=time.perf_counter)

    @property
    def done(self) -> bool:
        return self.first_success is not None or self.steps >= self.max_steps


def _set_render(env, on: bool) -> None:
    setter = getattr(env, "set_render", None)  # simulators that can skip rendering a step (MetaWorld)
    if setter is not None:
        setter(on)


def policy_observes(policy) -> tuple[bool, tuple[str, ...]]:
    """(whether it reads frames, the observation keys its state takes after the proprioception), as the
    policy declares them (`RobotDiftPolicy`: its encoder's registry entry); (True, ()) by default."""
    return bool(getattr(policy, "uses_frames", True)), tuple(getattr(policy, "state_obs", ()))


def policy_state(obs: dict, state_obs: tuple[str, ...], env) -> Any:
    """The state a policy conditions on: `obs["state"]`, then each `state_obs` key's (Dk,) values."""
    if not state_obs:
        return obs.get("state")
    missing = [k for k in ("state", *state_obs) if k not in obs]
    if missing:
        raise ValueError(
            f"the policy's state reads {list(state_obs)} after the proprioception, but {type(env).__name__} "
            f"observations have no {missing} (they have {sorted(obs)})"
        )
    parts = [np.asarray(obs[k], dtype=np.float32).reshape(-1) for k in ("state", *state_obs)]
    return np.concatenate(parts)  # (Ds,)


def _tile(obs: dict, env) -> np.ndarray:
    return tile_views(obs["images"], env.camera_names)


def run_episodes(
    policy,
    jobs: Sequence[tuple[str, int]],
    settings: EpisodeSettings,
    get_env: Callable[[str, int], Any],
    batch: int = 1,
    video: Callable[[str, int], bool] = lambda task, episode: False,
) -> Iterator[tuple[dict, list]]:
    """Run `jobs` [(task, episode)], up to `batch` at a time; yields (record, video frames) as each ends.

    `get_env(task, slot)` returns the environment instance for a running slot (one per slot and task).
    """
    if batch < 1:
        raise ValueError(f"batch={batch} must be >= 1")
    to = int(policy.n_obs_steps)
    start = to - 1
    n_exec = int(settings.n_action_steps or policy.n_action_steps)
    needs_env_state = bool(getattr(policy, "use_env_state", False))
    uses_frames, state_obs = policy_observes(policy)
    size = int(policy.image_size)
    blank = {cam: np.zeros((size, size, 3), np.uint8) for cam in policy.camera_names}  # never read
    device = policy_device(policy)
    pending = deque(jobs)
    running: dict[int, _Run] = {}

    def observe(run: _Run, obs: dict) -> None:
        env_state = run.env.full_observation if needs_env_state else None
        images = obs["images"] if uses_frames else blank
        run.history.append(images, policy_state(obs, state_obs, run.env), env_state)

    def begin(slot: int, task: str, episode: int) -> _Run:
        env = get_env(task, slot)
        if needs_env_state and not hasattr(type(env), "full_observation"):
            raise ValueError(
                f"{type(policy).__name__} needs privileged state, which {type(env).__name__} does not expose"
            )
        generator = torch.Generator(device=device).manual_seed(
            episode_generator_seed(settings.seed, task, episode)
        )
        run = _Run(
            task,
            episode,
            env,
            ObservationHistory.for_policy(policy),
            generator,
            settings.max_steps(task),
            video(task, episode),
        )
        policy.reset()
        _set_render(env, True)
        obs, info = env.reset(options={"episode": episode})
        run.layout = info.get("layout_seed")
        observe(run, obs)
        if run.record_video:
            run.frames.append(_tile(obs, env))
        return run

    def finish(run: _Run) -> tuple[dict, list]:
        record = {
            "task": run.task,
            "episode": run.episode,
            "success": run.first_success is not None,
            "first_success_step": run.first_success,
            "steps": run.steps,
            "policy_calls": run.calls,
            "layout_seed": run.layout,
            "seconds": time.perf_counter() - run.start,
        }
        return record, run.frames

    while pending or running:
        for slot in range(batch):
            if slot not in running and pending:
                running[slot] = begin(slot, *pending.popleft())
        planning = [r for r in running.values() if not r.queue]
        if planning:
            traj = plan_trajectories(
                policy,
                [r.history for r in planning],
                [r.env.instruction for r in planning],
                [r.generator for r in planning],
            )  # (B, H, Da)
            if tuple(traj.shape[:1]) != (len(planning),):
                raise ValueError(f"the policy planned {tuple(traj.shape)} for a batch of {len(planning)}")
            for run, t in zip(planning, traj, strict=True):
                run.queue.extend(check_trajectory(t, start, n_exec, run.env.action_dim))
                run.calls += 1
        for slot in list(running):
            run = running[slot]
            action = run.queue.popleft()
            # this step's frame is in the window of the next plan only if <= To-1 actions remain after it
            wanted = run.record_video or settings.render_all or len(run.queue) < to
            _set_render(run.env, wanted)
            obs, _, _, truncated, info = run.env.step(action)
            run.steps += 1
            if info["success"]:
                run.first_success = run.steps
            if run.record_video:
                run.frames.append(_tile(obs, run.env))
            if run.done or truncated:
                del running[slot]
                yield finish(run)
                continue
            if obs["images"] if uses_frames else wanted:
                observe(run, obs)
