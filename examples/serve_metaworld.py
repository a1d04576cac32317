"""A MetaWorld episode through the policy server and client, end to end over loopback.

    # a trained policy, served from this process on a free loopback port (the deployed path:
    # prepare_for_inference once, batched planning from per-connection histories)
    python examples/serve_metaworld.py --policy runs/stage2/policy --dtype bf16 --task button-press-topdown-v3
    # a server that is already running (`robot-dift serve --policy DIR --port 8000`)
    python examples/serve_metaworld.py --connect 127.0.0.1:8000 --task button-press-topdown-v3
    python examples/serve_metaworld.py --connect robot-pc:8000 --api-key-file ~/.robot_dift_key --episodes 10
    # wiring check without a checkpoint: the deterministic dummy policy (not a controller)
    python examples/serve_metaworld.py --dummy-policy --max-steps 40

The robot side is what a real deployment runs: render the cameras the server's metadata asks for at
its image size, send {"images", "prompt", "state"} each step through
`robot_dift.serve.client.ActionChunkBroker` (8 of the predicted actions, then a re-plan; it sends
"reset": True at every episode start and the To-1 frames before each re-plan), step the env with
the returned action. docs/serving.md has the protocol and how to do the same with openpi-client.
It prints one line per episode and a JSON summary (--out). When the server cannot be reached or
goes away mid-run, it prints one line saying so (no traceback), keeps the summary of the episodes
it finished (printed, and written to --out with the error), and exits with code 1.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

from robot_dift.io_utils import write_json_atomic  # noqa: E402
from robot_dift.serve.client import ActionChunkBroker, PolicyClient, PolicyServerError  # noqa: E402
from robot_dift.serve.remote_rollout import run_remote_episode  # noqa: E402
from robot_dift.serve.server import (  # noqa: E402
    ServerConfig,
    load_served_policy,
    read_api_key_file,
    serve_in_background,
)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--policy", metavar="DIR", help="saved policy directory, served from this process")
    src.add_argument("--connect", metavar="HOST:PORT", help="use a server that is already running")
    src.add_argument("--dummy-policy", action="store_true", help="serve the deterministic dummy policy")
    key = p.add_mutually_exclusive_group()
    key.add_argument(
        "--api-key", default=None, help="--connect: the server's API key (robot-dift serve --api-key)"
    )
    key.add_argument(
        "--api-key-file", default=None, metavar="PATH", help="--connect: read the API key from PATH"
    )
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
    p.add_argument(
        "--wait-for-server",
        type=float,
        default=30.0,
        metavar="S",
        help="retry connecting this long while the server is still starting (default 30 s)",
    )
    args = p.parse_args(argv)
    if not args.wait_for_server >= 0:
        p.error(f"--wait-for-server must be >= 0, got {args.wait_for_server}")
    if args.episodes < 1 or args.max_steps < 1:
        p.error(f"--episodes and --max-steps must be >= 1, got {args.episodes} and {args.max_steps}")
    if (args.api_key or args.api_key_file) and not args.connect:
        p.error("--api-key / --api-key-file apply with --connect (a server started here needs no key)")
    if args.api_key_file:
        try:
            args.api_key = read_api_key_file(args.api_key_file)
        except ValueError as err:
            p.error(str(err))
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


def run(args: argparse.Namespace, host: str, port: int) -> tuple[dict, str | None]:
    """The episodes against the server at host:port: (summary, None), or (summary of the episodes
    finished so far, the error's one line) when the server could not be reached or went away."""
    from robot_dift.sim.base import EnvConfig
    from robot_dift.sim.registry import make_env

    result: dict = {"task": args.task, "server": None, "episodes": [], "success_rate": None}
    episodes = result["episodes"]
    try:
        with PolicyClient(host, port, wait_for_server_s=args.wait_for_server, api_key=args.api_key) as client:
            meta = result["server"] = client.get_server_metadata()
            print(
                f"server {host}:{port}: {meta['policy_name']} cameras={meta['camera_names']} image="
                f"{meta['image_size']} To/H/Ta={meta['n_obs_steps']}/{meta['horizon']}/{meta['n_action_steps']}"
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
            try:
                for i in range(args.first_episode, args.first_episode + args.episodes):
                    summary = run_remote_episode(env, broker, episode=i, max_steps=args.max_steps).summary()
                    summary["episode"] = i
                    episodes.append(summary)
                    print(
                        f"episode {i}: success={summary['success']} steps={summary['steps']} "
                        f"plans={summary['plans']} plan round trip p50={summary['plan_latency_ms_p50']:.1f} ms "
                        f"(server forward p50={summary['server_infer_ms_p50']:.1f} ms)"
                    )
            finally:
                env.close()
    except (ConnectionError, PolicyServerError) as err:  # one line, no traceback; finished episodes kept
        error = str(err)
    else:
        error = None
    if episodes:
        result["success_rate"] = sum(e["success"] for e in episodes) / len(episodes)
    if error is not None:
        result["error"] = error
        result["episodes_requested"] = args.episodes
    return result, error


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    with served(args) as (host, port):
        result, error = run(args, host, port)
    episodes = result["episodes"]
    if episodes:
        print(f"success rate {result['success_rate']:.2f} over {len(episodes)} episode(s)")
    if args.out:
        write_json_atomic(args.out, result)
    if error is not None:
        kept = f"; the summary of the {len(episodes)} finished episode(s) is above" if episodes else ""
        where = f" (and in {args.out})" if args.out and episodes else ""
        print(
            f"serve_metaworld.py: stopped after {len(episodes)} of {args.episodes} episode(s): {error}{kept}{where}",
            file=sys.stderr,
        )
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
