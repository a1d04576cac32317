"""`robot-dift serve`: the policy server's command line.

    robot-dift serve --policy runs/quickstart/stage2/policy --port 8000
    robot-dift serve --dummy-policy --port 0        (robot-side wiring checks, no checkpoint)
    robot-dift serve --policy DIR --host 0.0.0.0 --api-key-file /etc/robot_dift/key   (a robot's network)

`robot_dift.serve.server` is the server (protocol, limits, batching); this module parses and calls.
"""

from __future__ import annotations

import argparse
import logging
import math

from robot_dift.constants import PRECISIONS
from robot_dift.serve.server import (
    ServerConfig,
    check_api_key,
    load_served_policy,
    read_api_key_file,
    serve_policy,
)
from robot_dift.serve.server import __doc__ as server_doc


def _api_key(args: argparse.Namespace) -> str | None:
    try:
        if args.api_key_file is not None:
            return read_api_key_file(args.api_key_file)
        return None if args.api_key is None else check_api_key(args.api_key)
    except ValueError as err:
        raise SystemExit(f"robot-dift serve: {err}") from None


def _run_cli(args: argparse.Namespace) -> int:
    api_key = _api_key(args)  # before loading a policy: a bad key fails at once
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO, format="%(asctime)s %(levelname)s %(message)s"
    )
    if not args.verbose:  # websockets logs every connection and /healthz probe at INFO
        logging.getLogger("websockets").setLevel(logging.WARNING)
    dummy_options = {
        "--dummy-cameras": args.dummy_cameras,
        "--dummy-image-size": args.dummy_image_size,
        "--dummy-compute-ms": args.dummy_compute_ms,
    }
    policy_options = {"--dtype": args.dtype, "--device": args.device}
    if args.dummy_policy:
        given = [name for name, value in policy_options.items() if value is not None]
        if given:
            raise SystemExit(f"robot-dift serve: {', '.join(given)} only apply with --policy")
        from robot_dift.serve.dummy import DummyPolicy, DummyPolicyConfig

        policy = DummyPolicy(
            DummyPolicyConfig(
                camera_names=tuple((args.dummy_cameras or "corner,gripperPOV").split(",")),
                image_size=args.dummy_image_size or 64,
                compute_ms=args.dummy_compute_ms or 0.0,
            )
        )
    else:
        given = [name for name, value in dummy_options.items() if value is not None]
        if given:
            raise SystemExit(f"robot-dift serve: {', '.join(given)} only apply with --dummy-policy")
        policy = load_served_policy(args.policy, args.dtype, args.device, args.runtime)
    try:
        config = ServerConfig(
            max_message_bytes=int(args.max_message_mb * 2**20),
            hard_max_message_bytes=int(max(args.max_message_mb * 4, 64) * 2**20),
            seed=args.seed,
            max_batch=args.max_batch,
            batch_wait_ms=args.batch_wait_ms,
            stateless=args.stateless,
            reset_after_idle_s=args.reset_after_idle,
            warn_idle_s=args.warn_idle or None,
            api_key=api_key,
            max_connections=args.max_connections or None,
        )
    except ValueError as err:
        raise SystemExit(f"robot-dift serve: {err}") from None
    try:
        serve_policy(policy, args.host, args.port, config)
    except OSError as err:  # the address is taken, or the host is not this machine's
        raise ValueError(f"cannot listen on {args.host}:{args.port}: {err.strerror or err}") from None
    return 0


def _port(text: str) -> int:
    port = int(text)
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"port {port} must be in 0..65535 (0 = any free port)")
    return port


def _positive_float(text: str) -> float:
    value = float(text)
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text!r}")
    return value


def _non_negative_float(text: str) -> float:
    value = float(text)
    if not (math.isfinite(value) and value >= 0):
        raise argparse.ArgumentTypeError(f"must be a number >= 0, got {text!r}")
    return value


def _non_negative_int(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be an integer >= 0, got {text!r}")
    return value


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {text!r}")
    return value


def register_cli(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "serve",
        help="websocket policy server (openpi wire convention)",
        description=server_doc.split("\n\n", 1)[0]
        + "\n\nSee docs/serving.md for the request and reply layout and every limit; clients: "
        "robot_dift.serve.client.PolicyClient or openpi_client.WebsocketClientPolicy.",
    )
    _policy_options(p)
    _network_options(p)
    _episode_options(p)
    p.set_defaults(func=_run_cli)


def _policy_options(p: argparse.ArgumentParser) -> None:
    """What is served and how it runs: the checkpoint (or the dummy), its dtype, device and runtime."""
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument(
        "--policy",
        metavar="DIR",
        help="checkpoint directory, loaded with robot_dift.policy.load_policy and prepared once with "
        "robot_dift.policy.inference.prepare_for_inference (cast, SDPA)",
    )
    source.add_argument(
        "--dummy-policy",
        action="store_true",
        help="serve the deterministic test policy (robot_dift.serve.dummy) instead of a checkpoint, "
        "to check robot-side wiring; its actions are NOT a controller",
    )
    p.add_argument(
        "--dtype",
        choices=PRECISIONS,
        default=None,
        help="--policy weights cast once to this dtype (default auto: bf16 where the device computes it "
        "natively - CUDA, a CPU with AVX512-BF16 or AMX - else fp32; fp16 needs CUDA); the action head stays fp32",
    )
    p.add_argument(
        "--device", default=None, help="--policy device, e.g. cuda or cpu (default: where it loads, the CPU)"
    )
    p.add_argument(
        "--runtime",
        choices=("torch", "onnx"),
        default="torch",
        help="torch (default; bf16 is the fastest path on a modern CPU) or onnx: --policy is then an "
        "`robot-dift export-onnx` folder run by ONNX Runtime (fp32; 1.3-1.5x torch fp32 here, see docs/deployment.md)",
    )


def _network_options(p: argparse.ArgumentParser) -> None:
    """Who may connect and how much they may ask: address, key, connection and message caps, batching."""
    p.add_argument(
        "--host",
        default="127.0.0.1",
        help="address to listen on (default 127.0.0.1, this machine only). Stay on 127.0.0.1 unless an API key "
        "is set: anyone who reaches the port can drive the robot; without a key, other addresses log a warning",
    )
    key = p.add_mutually_exclusive_group()
    key.add_argument(
        "--api-key",
        default=None,
        metavar="KEY",
        help="require openpi's 'Authorization: Api-Key KEY' header in the websocket handshake (openpi-client: "
        "WebsocketClientPolicy(api_key=KEY); robot_dift PolicyClient(api_key=KEY)); a wrong or missing key "
        "gets HTTP 401. A key on the command line is visible to other users of this machine (ps): prefer "
        "--api-key-file",
    )
    key.add_argument(
        "--api-key-file",
        default=None,
        metavar="PATH",
        help="read the API key from PATH (its text, surrounding whitespace dropped), e.g. a file made with "
        "`python -c 'import secrets; print(secrets.token_urlsafe(32))' > key && chmod 600 key`",
    )
    p.add_argument(
        "--max-connections",
        type=_non_negative_int,
        default=64,
        metavar="N",
        help="open websocket connections at most (default 64; 0 = no cap); a connection beyond them gets "
        "HTTP 503 with the reason, the ones already open are unaffected",
    )
    p.add_argument(
        "--port", type=_port, default=8000, help="TCP port (default 8000, openpi's default; 0 = any free)"
    )
    p.add_argument(
        "--max-message-mb",
        type=_positive_float,
        default=16.0,
        help="requests larger than this get an error reply (default 16 MiB); frames over max(4x this, 64 MiB) "
        "close the connection",
    )
    p.add_argument(
        "--max-batch",
        type=_positive_int,
        default=8,
        help="requests planned in one batched forward (default 8; 1 = one request per forward)",
    )
    p.add_argument(
        "--batch-wait-ms",
        type=_non_negative_float,
        default=5.0,
        help="when the policy is free and fewer requests are queued than connections are open, wait up to "
        "this long for more before the forward (default 5 ms; a lone robot never waits)",
    )


def _episode_options(p: argparse.ArgumentParser) -> None:
    """Episodes and history, the dummy policy's shape, the sampling seed, logging."""
    p.add_argument(
        "--stateless",
        action="store_true",
        help="keep no frame history: each request sends each camera's last K <= To frames as a (K, h, w, 3) "
        "stack (openpi's own servers are stateless), and is planned as an episode start",
    )
    p.add_argument(
        "--reset-after-idle",
        type=_positive_float,
        default=None,
        metavar="S",
        help="a request arriving more than S seconds after the previous reply on its connection starts a new "
        "episode (for clients whose reset() sends nothing, e.g. openpi-client); default off",
    )
    p.add_argument(
        "--warn-idle",
        type=_non_negative_float,
        default=5.0,
        metavar="S",
        help="warn once per connection (log and reply 'warning') when a request arrives more than S seconds "
        "after the previous reply, or with a changed prompt, without 'reset': True (default 5; 0 = "
        "prompt changes only)",
    )
    p.add_argument(
        "--dummy-cameras",
        default=None,
        help="--dummy-policy camera names, comma-separated (default corner,gripperPOV)",
    )
    p.add_argument(
        "--dummy-image-size", type=int, default=None, help="--dummy-policy square image side (default 64)"
    )
    p.add_argument(
        "--dummy-compute-ms",
        type=float,
        default=None,
        help="--dummy-policy added cost per call, ms (default 0)",
    )
    p.add_argument(
        "--seed",
        type=int,
        default=None,
        help="seed the policy's sampling noise at every episode start (every request when --stateless): "
        "the same observations give the same actions, batched or not; default: fresh entropy per episode",
    )
    p.add_argument("-v", "--verbose", action="store_true", help="log every rejected request")
