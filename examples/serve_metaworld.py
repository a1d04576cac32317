"""A MetaWorld episode through the policy server and client, end to end over loopback.

    # a trained policy, served from this process on a free loopback port (the deployed path:
    # prepare_for_inference once, batched planning from per-connection histories)
    python examples/serve_metaworld.py --policy runs/stage2/policy --dtype bf16 --task button-press-topdown-v3
    # a server that is already running (`robot-dift serve --policy DIR --port 8000`)
    python examples/serve_metaworld.py --connect 127.0.0.1:8000 --task button-press-topdown-v3
    # wiring check without a checkpoint: the deterministic dummy policy (not a controller)
    python examples/serve_metaworld.py --dummy-policy --max-steps 40

The robot side is what a real deployment runs: render the cameras the server's metadata asks for at
its image size, send {"images", "prompt", "state"} each step through
`robot_dift.serve.client.ActionChunkBroker` (8 of the predicted actions, then a re-plan; it sends
"reset": True at every episode start and the To-1 frames before each re-plan), step the env with
the returned action. docs/serving.md has the protocol and how to do the same with openpi-client. It prints one line per episode and a JSON summary (--out).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

from robot_dift.serve.client import ActionChunkBroker, PolicyClient  # noqa: E402
from robot_dift.serve.remote_rollout import run_remote_episode  # noqa: E402
from robot_dift.serve.server import ServerConfig, load_served_policy, serve_in_background  # noqa: E402


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--policy", metavar="DIR", help="saved policy directory, served from this process")
    src.add_argument("--connect", metavar="HOST:PORT", help="use a server that is already running")
    src.add_argument("--dummy-policy", action="store_true", help="serve the deterministic dummy policy")
    p.add_argument(
        "--dtype",
        choices=("fp32", "bf16", "fp16"),
        default="fp32",
        help="--policy weights cast once (default fp32)",
    )
    p.add_argument("--seed", type=int, default=None, help="served sampling noise seeded per episode")
    p.add_argument("--task", default="button-press-topdown-v3", help="MetaWorld v3 task name")
    p.add_argument("--episodes", type=int, default=1, help="number of episodes (held-out eval layouts)")
    p.add_argument("--first-episode", type=int, default=0, help="index of the first eval layout")
    p.add_argument("--max-steps", type=int, default=150, help="step cap per episode")
    p.add_argument(
        "--action-horizon", type=int, default=None, help="actions executed per chunk (default: Ta)"
    )
    p.add_argument("--out", type=Path, default=None, help="write the per-episode summary as JSON here")
    args = p.parse_args(argv)
    if args.episodes < 1 or args.max_steps < 1:
        p.error(f"--episodes and --max-steps must be >= 1, got {args.episodes} and {args.max_steps}")
    return args


def served(args: argparse.Namespace) -> contextlib.AbstractContextManager:
    """(host, port) of the server to use, starting one in this process unless --connect."""
    if args.connect:
        host, _, port = args.connect.rpartition(":")
        if not host or not port.isdigit():
            raise SystemExit(f"--connect wants HOST:PORT, got {args.connect!r}")
        return contextlib.nullcontext((host, int(port)))
    if args.dummy_policy:
        from robot_dift.serve.dummy import DummyPolicy, DummyPolicyConfig

        policy = DummyPolicy(DummyPolicyConfig(camera_names=("corner", "gripperPOV"), image_size=64))
    else:
        policy = load_served_policy(args.policy, args.dtype)

    @contextlib.contextmanager
    def background():
        with serve_in_background(
            policy, host="127.0.0.1", port=0, config=ServerConfig(seed=args.seed)
        ) as srv:
            yield srv.host, srv.port

    return background()


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    from robot_dift.sim.base import EnvConfig
    from robot_dift.sim.registry import make_env

    with served(args) as (host, port), PolicyClient(host, port, wait_for_server_s=30) as client:
        meta = client.get_server_metadata()
        print(
            f"server {host}:{port}: {meta['policy_name']} cameras={meta['camera_names']} "
            f"image={meta['image_size']} To/H/Ta={meta['n_obs_steps']}/{meta['horizon']}/{meta['n_action_steps']}"
        )
        broker = ActionChunkBroker(client, args.action_horizon or meta["n_action_steps"])
        env = make_env(
            EnvConfig(
                args.task,
                cameras=tuple(meta["camera_names"]),
                image_size=meta["image_size"],
                split="eval",
                max_steps=args.max_steps,
            )
        )
        episodes = []
        try:
            for i in range(args.first_episode, args.first_episode + args.episodes):
                summary = run_remote_episode(env, broker, episode=i, max_steps=args.max_steps).summary()
                summary["episode"] = i
                episodes.append(summary)
                print(
                    f"episode {i}: success={summary['success']} steps={summary['steps']} plans={summary['plans']} "
                    f"plan round trip p50={summary['plan_latency_ms_p50']:.1f} ms "
                    f"(server forward p50={summary['server_infer_ms_p50']:.1f} ms)"
                )
        finally:
            env.close()
    result = {
        "task": args.task,
        "server": meta,
        "episodes": episodes,
        "success_rate": sum(e["success"] for e in episodes) / len(episodes),
    }
    print(f"success rate {result['success_rate']:.2f} over {len(episodes)} episode(s)")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        tmp = args.out.with_name(f".{args.out.name}.tmp")
        tmp.write_text(json.dumps(result, indent=2))
        os.replace(tmp, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
