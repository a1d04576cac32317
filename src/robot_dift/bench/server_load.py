"""Load benchmark of the policy server on loopback: throughput and latency under concurrent clients.

    python -m robot_dift.bench.server_load --out runs/bench/server_load.json
    python -m robot_dift.bench.server_load --clients 1,2,4,8 --requests 100 --compute-ms 20 --out FILE.json

The server runs in its own process (as in deployment), serving the deterministic dummy policy
(`robot_dift.serve.dummy`) whose forward costs a fixed `--compute-ms` ("sleep": the thread waits,
like a GPU forward; "spin": it burns a CPU core, like a CPU forward). For each client count N,
N client threads in this process (one websocket connection each, `PolicyClient`) send
`--requests` timed requests each, after `--warmup` untimed ones, all starting together. Latency is
the client-side round trip of one `infer` (pack, send, server decode + queue + forward, reply,
unpack); throughput is all timed requests over the wall time of the level.

The server runs one forward at a time (one lock around the policy), so with N clients the
expected figures are throughput <= 1000 / compute_ms and latency ~ N x compute_ms: the benchmark
measures how close the server gets to that bound and what it adds on top (wire + event loop).
With --compute-ms 0 it measures the server's own per-request cost.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import signal
import statistics
import sys
import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

HOST = "127.0.0.1"  # loopback only


@dataclass(frozen=True)
class ServerLoadConfig:
    clients: tuple[int, ...] = (1, 2, 4, 8)
    requests_per_client: int = 100
    warmup_per_client: int = 5
    compute_ms: float = 20.0
    cost_kind: str = "sleep"
    image_size: int = 224
    cameras: tuple[str, ...] = ("corner", "gripperPOV")
    use_state: bool = True

    def __post_init__(self) -> None:
        if not self.clients or any(n < 1 for n in self.clients):
            raise ValueError(f"clients must be positive counts, got {self.clients=}")
        if self.requests_per_client < 1 or self.warmup_per_client < 0:
            raise ValueError(
                f"need requests_per_client >= 1, warmup >= 0: {self.requests_per_client=}, {self.warmup_per_client=}"
            )
        if self.compute_ms < 0:
            raise ValueError(f"compute_ms must be >= 0, got {self.compute_ms=}")
        if self.cost_kind not in ("sleep", "spin"):
            raise ValueError(f"cost_kind must be 'sleep' or 'spin', got {self.cost_kind=}")
        if not 8 <= self.image_size <= 1024:
            raise ValueError(f"image_size must be in [8, 1024], got {self.image_size=}")


def _policy_config(config: ServerLoadConfig):
    from robot_dift.serve.dummy import DummyPolicyConfig

    return DummyPolicyConfig(
        camera_names=config.cameras,
        image_size=config.image_size,
        use_state=config.use_state,
        state_dim=4 if config.use_state else 0,
        compute_ms=config.compute_ms,
        cost_kind=config.cost_kind,  # type: ignore[arg-type]
    )


def _server_process(config: ServerLoadConfig, port_pipe) -> None:
    """Child process: serve the dummy policy on a free loopback port until SIGTERM."""
    import asyncio

    from robot_dift.serve.dummy import DummyPolicy
    from robot_dift.serve.server import PolicyServer

    server = PolicyServer(DummyPolicy(_policy_config(config)))

    async def main() -> None:
        loop = asyncio.get_running_loop()
        stop = loop.create_future()
        loop.add_signal_handler(signal.SIGTERM, lambda: stop.done() or stop.set_result(None))
        await server.run(HOST, 0, stop, on_ready=port_pipe.send)

    asyncio.run(main())


def _observation(config: ServerLoadConfig, rng: np.random.Generator) -> dict[str, Any]:
    s = config.image_size
    obs: dict[str, Any] = {
        "images": {cam: rng.integers(0, 256, (s, s, 3), dtype=np.uint8) for cam in config.cameras},
        "prompt": "put the peg into the hole",
    }
    if config.use_state:
        obs["state"] = rng.normal(size=4).astype(np.float32)
    return obs


def _percentile(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q))


def run_level(config: ServerLoadConfig, port: int, n_clients: int, progress: Any = None) -> dict[str, Any]:
    """N concurrent clients, each `requests_per_client` timed requests; returns one result record."""
    from robot_dift.serve.client import PolicyClient

    clients = [PolicyClient(HOST, port, timeout_s=600) for _ in range(n_clients)]
    latencies: list[list[float]] = [[] for _ in range(n_clients)]
    server_infer: list[list[float]] = [[] for _ in range(n_clients)]
    server_queue: list[list[float]] = [[] for _ in range(n_clients)]
    errors: list[BaseException] = []
    start = threading.Barrier(n_clients + 1)
    lock = threading.Lock()

    def worker(i: int) -> None:
        try:
            rng = np.random.default_rng(i)
            obs = _observation(config, rng)
            client = clients[i]
            client.reset()
            for _ in range(config.warmup_per_client):
                client.infer(obs)
            start.wait()
            for _ in range(config.requests_per_client):
                t0 = time.perf_counter()
                reply = client.infer(obs)
                latencies[i].append((time.perf_counter() - t0) * 1000)
                server_infer[i].append(reply["server_timing"]["infer_ms"])
                server_queue[i].append(reply["server_timing"]["queue_ms"])
                if progress is not None:
                    with lock:
                        progress.update(1)
        except BaseException as err:  # reported after the level
            errors.append(err)
            start.abort()

    threads = [threading.Thread(target=worker, args=(i,), daemon=True) for i in range(n_clients)]
    for t in threads:
        t.start()
    try:
        start.wait()
    except threading.BrokenBarrierError:
        pass
    t_start = time.perf_counter()
    for t in threads:
        t.join()
    wall_s = time.perf_counter() - t_start
    for c in clients:
        c.close()
    if errors:
        raise RuntimeError(f"a client failed at {n_clients} clients: {errors[0]!r}") from errors[0]
    lat = [x for xs in latencies for x in xs]
    infer = [x for xs in server_infer for x in xs]
    queue = [x for xs in server_queue for x in xs]
    n = len(lat)
    bound = 1000 / config.compute_ms if config.compute_ms > 0 else None
    throughput = n / wall_s
    return {
        "clients": n_clients,
        "requests": n,
        "wall_s": wall_s,
        "throughput_rps": throughput,
        "bound_rps": bound,
        "efficiency": throughput / bound if bound else None,
        "latency_ms": {
            "p50": _percentile(lat, 50),
            "p90": _percentile(lat, 90),
            "p99": _percentile(lat, 99),
            "mean": statistics.fmean(lat),
            "max": max(lat),
        },
        "server_infer_ms_p50": _percentile(infer, 50),
        "server_queue_ms_p50": _percentile(queue, 50),
        "overhead_ms_p50": _percentile(
            [lt - it - qt for lt, it, qt in zip(lat, infer, queue, strict=True)], 50
        ),
    }


def run_benchmark(config: ServerLoadConfig, show_progress: bool = True) -> dict[str, Any]:
    from tqdm import tqdm

    load_before = os.getloadavg()[0]
    ctx = mp.get_context("spawn")
    receive, send = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_server_process, args=(config, send), daemon=True)
    proc.start()
    try:
        if not receive.poll(120):
            raise RuntimeError(f"the server process did not start (exit code {proc.exitcode})")
        port = int(receive.recv())
        total = sum(config.clients) * config.requests_per_client
        results = []
        with tqdm(total=total, desc="server load", unit="req", disable=not show_progress) as bar:
            for n in config.clients:
                bar.set_postfix(clients=n)
                results.append(run_level(config, port, n, bar))
    finally:
        if proc.is_alive():
            os.kill(proc.pid, signal.SIGTERM)
            proc.join(timeout=10)
        if proc.is_alive():
            proc.kill()
    import msgpack
    import websockets

    from robot_dift.serve import wire

    request_bytes = len(wire.packb(_observation(config, np.random.default_rng(0))))
    return {
        "benchmark": "server_load",
        "config": asdict(config),
        "request_bytes": request_bytes,
        "machine": {
            "platform": platform.platform(),
            "python": sys.version.split()[0],
            "cpu_count": os.cpu_count(),
            "websockets": websockets.__version__,
            "msgpack": ".".join(map(str, msgpack.version)),
            "transport": f"loopback {HOST}, server in its own process, clients as threads of one process",
            # other work on the machine inflates latency: record the 1-minute load average around the run
            "loadavg_1min_before": load_before,
            "loadavg_1min_after": os.getloadavg()[0],
        },
        "results": results,
    }


def format_table(report: dict[str, Any]) -> str:
    c = report["config"]
    head = (
        f"policy server load: dummy policy, {c['compute_ms']:g} ms {c['cost_kind']} per forward, "
        f"{len(c['cameras'])} x {c['image_size']} px images ({report['request_bytes'] / 1024:.0f} KiB/request), "
        f"{c['requests_per_client']} requests per client"
    )
    cols = f"{'clients':>7} {'req/s':>8} {'bound':>7} {'eff':>5} {'p50 ms':>8} {'p90 ms':>8} {'p99 ms':>8} {'queue p50':>9} {'overhead p50':>12}"
    m = report["machine"]
    head += f"\n{m['cpu_count']} CPUs, 1-min load average {m['loadavg_1min_before']:.1f} -> {m['loadavg_1min_after']:.1f}"
    lines = [head, cols, "-" * len(cols)]
    for r in report["results"]:
        lat = r["latency_ms"]
        bound = f"{r['bound_rps']:.1f}" if r["bound_rps"] else "-"
        eff = f"{r['efficiency']:.2f}" if r["efficiency"] else "-"
        lines.append(
            f"{r['clients']:>7} {r['throughput_rps']:>8.1f} {bound:>7} {eff:>5} {lat['p50']:>8.2f} {lat['p90']:>8.2f} "
            f"{lat['p99']:>8.2f} {r['server_queue_ms_p50']:>9.2f} {r['overhead_ms_p50']:>12.2f}"
        )
    lines.append(
        "bound = 1000 / compute_ms (one forward at a time); overhead = latency - server queue - forward"
    )
    return "\n".join(lines)


def _write_json_atomic(path: Path, data: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_text(json.dumps(data, indent=2))
    os.replace(tmp, path)


def _int_list(text: str) -> tuple[int, ...]:
    try:
        values = tuple(int(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated integers like 1,2,4,8, got {text!r}"
        ) from None
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"client counts must be >= 1, got {text!r}")
    return values


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, type=Path, help="JSON file for the results (written atomically)")
    p.add_argument(
        "--clients", type=_int_list, default=(1, 2, 4, 8), help="concurrent client counts (default 1,2,4,8)"
    )
    p.add_argument(
        "--requests", type=int, default=100, help="timed requests per client at each level (default 100)"
    )
    p.add_argument(
        "--warmup", type=int, default=5, help="untimed requests per client before each level (default 5)"
    )
    p.add_argument(
        "--compute-ms", type=float, default=20.0, help="fixed cost of one dummy forward, ms (default 20)"
    )
    p.add_argument(
        "--cost-kind",
        choices=("sleep", "spin"),
        default="sleep",
        help="sleep: the forward waits (GPU-like, default); spin: it keeps a CPU core busy (CPU-like)",
    )
    p.add_argument(
        "--image-size", type=int, default=224, help="square image side sent per camera (default 224)"
    )
    p.add_argument(
        "--cameras", default="corner,gripperPOV", help="comma-separated camera names (default 2 views)"
    )
    p.add_argument("--no-state", action="store_true", help="send no proprioceptive state")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")


def run(args: argparse.Namespace) -> int:
    config = ServerLoadConfig(
        clients=args.clients,
        requests_per_client=args.requests,
        warmup_per_client=args.warmup,
        compute_ms=args.compute_ms,
        cost_kind=args.cost_kind,
        image_size=args.image_size,
        cameras=tuple(args.cameras.split(",")),
        use_state=not args.no_state,
    )
    report = run_benchmark(config, show_progress=not args.no_progress)
    _write_json_atomic(args.out, report)
    print(format_table(report))
    print(f"wrote {args.out}")
    return 0


def register_cli(subparsers: argparse._SubParsersAction) -> None:
    """Adds `server-load` to a benchmark command's subparsers (e.g. `robot-dift bench server-load`)."""
    p = subparsers.add_parser(
        "server-load",
        help="policy server throughput and latency under concurrent clients",
        description=__doc__.split("\n\n", 1)[0],
    )
    add_arguments(p)
    p.set_defaults(func=run)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m robot_dift.bench.server_load",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
