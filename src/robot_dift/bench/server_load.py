"""Load benchmark of the policy server on loopback: throughput and latency under concurrent clients,
with and without batching, and the stall a hostile message causes other clients.

    python -m robot_dift.bench.server_load --out docs/measured/server_load.json --hostile
    python -m robot_dift.bench.server_load --policy dummy --compute-ms 20 --clients 1,2,4,8 --out FILE.json

The server runs in its own process (as in deployment). `--policy tiny` (default) builds a tiny
random-weight `RobotDiftPolicy` (preset "tiny", cameras corner + gripperPOV), saves it to a folder
and has the server process load it through the deployed path (`load_served_policy`:
`prepare_for_inference`, `plan_trajectories`); `--policy DIR` loads a saved policy; `--policy
dummy` serves the deterministic dummy policy (`robot_dift.serve.dummy`) whose forward costs a
fixed `--compute-ms` ("sleep": the thread waits, like a GPU forward; "spin": it burns a CPU core).

Each mode (unbatched: `--max-batch 1`; batched: `--max-batch N --batch-wait-ms W`) has its own
server process, both running throughout. For each client count, that many client threads in this
process (one websocket connection each, `PolicyClient`) send `--requests` timed requests each,
after `--warmup` untimed ones, all starting together; every request carries a new frame. The
requests are split into `--rounds` rounds, and every round runs each level on each mode in turn,
so a change in the machine's load (it is shared) hits both modes alike. Latency is the client-side round
trip of one `infer` (pack, send, server decode + queue + forward, reply, unpack); throughput is
all timed requests over the wall time of the level. The JSON puts the modes side by side (ratios
batched / unbatched) and records the 1-minute load average around every level: other work on
the machine inflates latency.

`--hostile` adds the container-bomb check, against a server of the same cameras and image size
serving a dummy policy of no cost (so the probe's round trip is the server's own): a probe client
keeps re-planning while another client sends each message of `hostile_messages` (wide, deep,
many-small-maps, long-key, ext, big-bin shapes, each close to max_message_bytes); it records the
probe's worst round trip overlapping each bomb and the server process's peak memory growth.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import multiprocessing as mp
import os
import signal
import statistics
import sys
import tempfile
import threading
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from robot_dift.bench.harness import (
    Timer,
    bench_main,
    command_line,
    describe_machine,
    load_1min,
    load_average,
    percentile,
    sample_stats,
)
from robot_dift.constants import PRECISIONS
from robot_dift.io_utils import write_json_atomic
from robot_dift.serve.dummy import DummyPolicy, DummyPolicyConfig

HOST = "127.0.0.1"  # loopback only
TINY_CAMERAS = ("corner", "gripperPOV")


@dataclass(frozen=True)
class ServerLoadConfig:
    clients: tuple[int, ...] = (1, 2, 4, 8)
    requests_per_client: int = 30
    warmup_per_client: int = 3
    policy: str = "tiny"  # "tiny" | "dummy" | a saved policy folder
    dtype: str = "fp32"  # the served policy's dtype (not for the dummy)
    max_batch: int = 8  # the batched mode; the unbatched mode uses 1
    batch_wait_ms: float = 5.0
    compare_unbatched: bool = True
    compute_ms: float = 20.0  # dummy only
    cost_kind: str = "sleep"  # dummy only
    image_size: int = 224  # dummy only (a real policy's metadata fixes it)
    cameras: tuple[str, ...] = ("corner", "gripperPOV")  # dummy only
    use_state: bool = True  # dummy only
    hostile: bool = False
    torch_threads: int | None = None  # the server process's torch intra-op threads (None: torch's default)
    rounds: int = 3  # the requests of each level are split into rounds, interleaved across modes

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
        if self.rounds < 1:
            raise ValueError(f"rounds must be >= 1, got {self.rounds=}")
        if self.max_batch < 1 or self.batch_wait_ms < 0:
            raise ValueError(
                f"need max_batch >= 1, batch_wait_ms >= 0: {self.max_batch=}, {self.batch_wait_ms=}"
            )

    @property
    def is_dummy(self) -> bool:
        return self.policy == "dummy"


def _dummy_policy(config: ServerLoadConfig):
    return DummyPolicy(
        DummyPolicyConfig(
            camera_names=config.cameras,
            image_size=config.image_size,
            use_state=config.use_state,
            state_dim=4 if config.use_state else 0,
            compute_ms=config.compute_ms,
            cost_kind=config.cost_kind,  # type: ignore[arg-type]
        )
    )


def build_tiny_policy(folder: Path) -> Path:
    """A tiny random-weight RobotDiftPolicy saved to `folder` (what `--policy tiny` serves)."""
    import torch  # lazy: heavy dependency (torch)

    # lazy: keeps 'bench --help' free of transformers/diffusers
    from robot_dift.policy.policy import RobotDiftPolicy
    from robot_dift.presets import resolve_encoder, resolve_policy

    torch.manual_seed(0)
    config = resolve_policy("tiny", resolve_encoder("tiny", "robot-dift"), camera_names=TINY_CAMERAS)
    RobotDiftPolicy(config).save_pretrained(folder)
    return folder


def _server_process(config: ServerLoadConfig, policy_dir: str | None, server_kwargs: dict, port_pipe) -> None:
    """Child process: serve the policy on a free loopback port until SIGTERM."""

    import torch  # lazy: heavy dependency (torch)

    # lazy: keeps 'bench --help' free of websockets/msgpack
    from robot_dift.serve.server import PolicyServer, ServerConfig, load_served_policy

    if config.torch_threads is not None:
        torch.set_num_threads(config.torch_threads)
    policy = _dummy_policy(config) if policy_dir is None else load_served_policy(policy_dir, config.dtype)
    server = PolicyServer(policy, ServerConfig(**server_kwargs))

    async def main() -> None:
        loop = asyncio.get_running_loop()
        stop = loop.create_future()
        loop.add_signal_handler(signal.SIGTERM, lambda: stop.done() or stop.set_result(None))
        await server.run(HOST, 0, stop, on_ready=port_pipe.send)

    asyncio.run(main())


class ServerProcess:
    """`with ServerProcess(config, policy_dir, max_batch=8) as srv:` srv.port, srv.pid, srv.memory()."""

    def __init__(self, config: ServerLoadConfig, policy_dir: str | None, **server_kwargs: Any) -> None:
        self.args = (config, policy_dir, server_kwargs)

    def __enter__(self) -> ServerProcess:
        ctx = mp.get_context("spawn")
        receive, send = ctx.Pipe(duplex=False)
        self.proc = ctx.Process(target=_server_process, args=(*self.args, send), daemon=True)
        self.proc.start()
        if not receive.poll(180):
            self.__exit__()
            raise RuntimeError(f"the server process did not start (exit code {self.proc.exitcode})")
        self.port = int(receive.recv())
        self.pid = self.proc.pid
        return self

    def memory(self) -> dict[str, float]:
        """The server process's resident memory now and at its peak, MiB (Linux /proc)."""
        fields = {}
        for line in Path(f"/proc/{self.pid}/status").read_text().splitlines():
            key, _, value = line.partition(":")
            if key in ("VmRSS", "VmHWM"):
                fields[key] = int(value.split()[0]) / 1024
        return {"rss_mib": fields["VmRSS"], "peak_rss_mib": fields["VmHWM"]}

    def __exit__(self, *exc: object) -> None:
        if self.proc.is_alive():
            os.kill(self.proc.pid, signal.SIGTERM)
            self.proc.join(timeout=10)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join(timeout=10)


def observation_for(metadata: dict[str, Any], rng: np.random.Generator) -> dict[str, Any]:
    """A random request that fits the served policy (cameras, image size, state)."""
    s = int(metadata["image_size"])
    obs: dict[str, Any] = {
        "images": {cam: rng.integers(0, 256, (s, s, 3), dtype=np.uint8) for cam in metadata["camera_names"]},
        "prompt": "put the peg into the hole",
    }
    if metadata["use_state"]:
        obs["state"] = rng.normal(size=int(metadata["state_dim"] or 4)).astype(np.float32)
    return obs


def measure_level(
    config: ServerLoadConfig, port: int, n_clients: int, n_requests: int, progress: Any = None
) -> dict[str, Any]:
    """N concurrent clients, each `n_requests` timed requests; the raw round trips and timings."""
    from robot_dift.serve.client import PolicyClient  # lazy: keeps 'bench --help' free of websockets/msgpack

    load_before = load_1min()
    clients = [PolicyClient(HOST, port, timeout_s=600) for _ in range(n_clients)]
    latencies: list[list[float]] = [[] for _ in range(n_clients)]
    timings: list[list[dict]] = [[] for _ in range(n_clients)]
    errors: list[BaseException] = []
    start = threading.Barrier(n_clients + 1)
    lock = threading.Lock()

    def worker(i: int) -> None:
        try:
            rng = np.random.default_rng(i)
            client = clients[i]
            meta = client.get_server_metadata()
            frames = [observation_for(meta, rng) for _ in range(4)]  # a new frame every request
            client.reset()
            for k in range(config.warmup_per_client):
                client.infer(frames[k % 4])
            start.wait()
            for k in range(n_requests):
                with Timer() as t:
                    reply = client.infer(frames[k % 4])
                latencies[i].append(t.seconds * 1000)
                timings[i].append(reply["server_timing"])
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
    with Timer() as wall:
        for t in threads:
            t.join()
    for c in clients:
        c.close()
    if errors:
        raise RuntimeError(f"a client failed at {n_clients} clients: {errors[0]!r}") from errors[0]
    return {
        "latency_ms": [x for xs in latencies for x in xs],
        "timing": [x for xs in timings for x in xs],
        "wall_s": wall.seconds,
        "loadavg_1min": [load_before, load_1min()],
    }


def summarise_level(config: ServerLoadConfig, n_clients: int, parts: list[dict[str, Any]]) -> dict[str, Any]:
    """One result record from the level's measurements (one per round)."""
    lat = [x for p in parts for x in p["latency_ms"]]
    tim = [x for p in parts for x in p["timing"]]
    infer = [t["infer_ms"] for t in tim]
    queue = [t["queue_ms"] for t in tim]
    wall_s = sum(p["wall_s"] for p in parts)
    result = {
        "clients": n_clients,
        "requests": len(lat),
        "wall_s": wall_s,
        "throughput_rps": len(lat) / wall_s,
        "latency_ms": sample_stats(lat, "p50", "p90", "p99", "mean", "max"),
        "server_infer_ms_p50": percentile(infer, 50),
        "server_queue_ms_p50": percentile(queue, 50),
        "batch_size_mean": statistics.fmean(t["batch_size"] for t in tim),
        "overhead_ms_p50": percentile(
            [lt - it - qt for lt, it, qt in zip(lat, infer, queue, strict=True)], 50
        ),
        "loadavg_1min": [parts[0]["loadavg_1min"][0], parts[-1]["loadavg_1min"][1]],
    }
    if config.is_dummy and config.compute_ms > 0:
        result["one_forward_bound_rps"] = 1000 / config.compute_ms
    return result


# -- hostile messages -----------------------------------------------------------------------------
def hostile_messages(max_bytes: int, camera: str = "corner") -> dict[str, bytes]:
    """Container bombs and other expensive-to-decode messages of about `max_bytes` bytes, each under
    the byte limit: what msgpack would spend seconds and gigabytes on without structural limits."""
    from robot_dift.serve import wire  # lazy: keeps 'bench --help' free of msgpack

    n = max_bytes - 64

    def array32(count: int) -> bytes:
        return b"\xdd" + count.to_bytes(4, "big")

    def map16(count: int) -> bytes:
        return b"\xde" + count.to_bytes(2, "big")

    key = b"\xda\xff\xff" + b"k" * 65535  # a 64 KiB str key (max_str_len)
    n_keys = min(255, n // (len(key) + 1))
    inner_ext = b"\xd4\x01\x00"
    nested_ext = inner_ext
    for _ in range(4):  # an ext whose payload is msgpack holding an ext, four levels down
        nested_ext = b"\xc7" + len(nested_ext).to_bytes(1, "big") + b"\x02" + nested_ext
    block = b"\xdc\x04\x00" + b"\x90" * 1024  # a legal 1024-entry array of empty arrays
    soup = [{"k": None} for _ in range(1000)]  # 3001 values: under max_objects, decoded in full
    big = np.zeros(n - 200, np.uint8)
    return {
        "wide_flat_nils": array32(n) + b"\xc0" * n,
        "wide_flat_ints": array32(n) + b"\x01" * n,
        "wide_empty_arrays": array32(n) + b"\x90" * n,
        "many_1024_arrays": array32(n // len(block)) + block * (n // len(block)),
        "deep_nesting": b"\x91" * n,
        "many_small_maps": array32(n // 4) + b"\x81\xa1a\xc0" * (n // 4),
        "long_str_keys": map16(n_keys) + (key + b"\xc0") * n_keys,
        "ext_types": array32(n // 3) + inner_ext * (n // 3),
        "nested_ext": array32(n // len(nested_ext)) + nested_ext * (n // len(nested_ext)),
        "many_cameras": wire.packb({"images": {f"cam{i:06d}": 0 for i in range(min(100_000, n // 12))}}),
        "objects_under_limit": wire.packb({"images": {camera: soup}, "prompt": "x"}),
        "big_bin_bad_shape": wire.packb({"images": {camera: big}, "prompt": "x"}),
    }


def run_hostile(
    server: ServerProcess,
    metadata: dict[str, Any],
    max_bytes: int,
    repeats: int = 2,
    probe_gap_s: float = 0.005,
) -> dict[str, Any]:
    """A probe client re-plans continuously while another client sends every hostile message
    `repeats` times; returns the probe's round trips around each bomb and the server's memory growth."""
    from websockets.sync.client import connect  # lazy: keeps 'bench --help' free of websockets

    from robot_dift.serve import wire  # lazy: keeps 'bench --help' free of msgpack
    from robot_dift.serve.client import PolicyClient  # lazy: keeps 'bench --help' free of websockets/msgpack

    bombs = hostile_messages(max_bytes, metadata["camera_names"][0])
    probe_log: list[tuple[float, float]] = []  # (start, end) perf_counter of every probe round trip
    stop = threading.Event()
    errors: list[BaseException] = []

    def probe() -> None:
        try:
            with PolicyClient(HOST, server.port, timeout_s=60) as client:
                obs = observation_for(metadata, np.random.default_rng(0))
                while not stop.is_set():
                    with Timer() as t:
                        client.infer(obs)
                    probe_log.append((t.start, t.end))
                    time.sleep(probe_gap_s)
        except BaseException as err:
            errors.append(err)

    thread = threading.Thread(target=probe, daemon=True)
    thread.start()
    time.sleep(1.0)  # warm: the probe's steady round trip before any bomb
    baseline = [e - s for s, e in probe_log]
    memory_before = server.memory()
    results = []
    with connect(f"ws://{HOST}:{server.port}", compression=None, max_size=None, open_timeout=30) as ws:
        ws.recv(timeout=30)  # metadata
        for name, data in bombs.items():
            worst, replies, reply_bytes, overlaps = 0.0, [], 0, 0
            for _ in range(repeats):
                with Timer() as t:
                    ws.send(data)
                    reply = ws.recv(timeout=120)
                time.sleep(0.05)  # let the probe finish the round trip that overlapped the bomb
                replies.append(t.seconds * 1000)
                reply_bytes = max(reply_bytes, len(reply))
                overlapping = [e - s for s, e in list(probe_log) if e >= t.start and s <= t.end]
                worst = max([worst, *overlapping])
                overlaps += len(overlapping)
            error = json.loads(reply)["error"] if isinstance(reply, str) else str(wire.unpackb(reply))[:80]
            results.append(
                {
                    "message": name,
                    "bytes": len(data),
                    "reply_ms_max": max(replies),
                    "reply_bytes": reply_bytes,
                    "probe_round_trip_ms_max": worst * 1000
                    if overlaps
                    else None,  # None: the reply came first
                    "probe_round_trips_overlapping": overlaps,
                    "error": error[:160],
                }
            )
    stop.set()
    thread.join(timeout=60)
    if errors:
        raise RuntimeError(f"the probe client failed: {errors[0]!r}") from errors[0]
    memory_after = server.memory()
    return {
        "max_message_bytes": max_bytes,
        "repeats": repeats,
        "probe_round_trip_ms_p50_before": percentile(baseline, 50) * 1000 if baseline else None,
        "probe_round_trip_ms_max_during_bombs": max(r["probe_round_trip_ms_max"] or 0.0 for r in results),
        "server_rss_mib_before": memory_before["rss_mib"],
        "server_peak_rss_mib_after": memory_after["peak_rss_mib"],
        # conservative: the peak reached at any time since the bombs began, over the resident size before them
        "server_peak_growth_mib": memory_after["peak_rss_mib"] - memory_before["rss_mib"],
        "messages": results,
    }


# -- the benchmark --------------------------------------------------------------------------------
def _split(total: int, rounds: int) -> list[int]:
    """`total` requests in `rounds` near-equal parts (no empty part)."""
    rounds = max(1, min(rounds, total))
    return [total // rounds + (1 if i < total % rounds else 0) for i in range(rounds)]


def _modes(config: ServerLoadConfig) -> dict[str, dict[str, Any]]:
    modes = {}
    if config.compare_unbatched:
        modes["unbatched"] = {"max_batch": 1, "batch_wait_ms": 0.0}
    modes["batched"] = {"max_batch": config.max_batch, "batch_wait_ms": config.batch_wait_ms}
    return modes


def _comparison(runs: dict[str, dict]) -> list[dict[str, Any]]:
    if not {"batched", "unbatched"} <= runs.keys():
        return []
    rows = []
    for off, on in zip(runs["unbatched"]["results"], runs["batched"]["results"], strict=True):
        row: dict[str, Any] = {"clients": off["clients"]}
        row["rps"] = {"unbatched": off["throughput_rps"], "batched": on["throughput_rps"]}
        row["rps_ratio"] = on["throughput_rps"] / off["throughput_rps"]
        for q in ("p50", "p99"):
            a, b = off["latency_ms"][q], on["latency_ms"][q]
            row[f"{q}_ms"] = {"unbatched": a, "batched": b}
            row[f"{q}_ratio"] = b / a
        rows.append(row)
    return rows


def run_benchmark(config: ServerLoadConfig, show_progress: bool = True) -> dict[str, Any]:
    from robot_dift.serve.client import PolicyClient  # lazy: keeps 'bench --help' free of websockets/msgpack

    load_before = load_average()
    with tempfile.TemporaryDirectory(prefix="robot-dift-load-") as tmp:
        if config.is_dummy:
            policy_dir = None
        elif config.policy == "tiny":
            policy_dir = str(build_tiny_policy(Path(tmp) / "tiny_policy"))
        else:
            policy_dir = config.policy
        modes = _modes(config)
        metadata: dict[str, Any] = {}
        total = sum(config.clients) * config.requests_per_client * len(modes)
        parts: dict[tuple[str, int], list] = {(m, n): [] for m in modes for n in config.clients}
        with (
            contextlib.ExitStack() as stack,
            tqdm(total=total, desc="server load", unit="req", disable=not show_progress) as bar,
        ):
            servers = {
                m: stack.enter_context(ServerProcess(config, policy_dir, **kw)) for m, kw in modes.items()
            }
            with PolicyClient(HOST, next(iter(servers.values())).port) as c:
                metadata = c.get_server_metadata()
            # rounds x levels x modes, interleaved: a change of machine load hits every mode alike
            per_round = _split(config.requests_per_client, config.rounds)
            for n_requests in per_round:
                for n in config.clients:
                    for mode, srv in servers.items():
                        bar.set_postfix(mode=mode, clients=n)
                        parts[(mode, n)].append(measure_level(config, srv.port, n, n_requests, bar))
            runs = {
                mode: {
                    "server": kw,
                    "results": [summarise_level(config, n, parts[(mode, n)]) for n in config.clients],
                    "server_memory_mib": servers[mode].memory(),
                }
                for mode, kw in modes.items()
            }
        hostile = None
        if config.hostile:  # against a dummy policy of no cost: the probe's round trip is the server's own
            probe_config = replace(
                config,
                policy="dummy",
                compute_ms=0.0,
                cameras=tuple(metadata["camera_names"]),
                image_size=int(metadata["image_size"]),
                use_state=False,
            )
            with ServerProcess(probe_config, None, **_modes(config)["batched"]) as srv:
                with PolicyClient(HOST, srv.port) as c:
                    hostile = run_hostile(srv, c.get_server_metadata(), 16 * 2**20)
    import msgpack  # lazy: keeps 'bench --help' free of msgpack
    import torch  # lazy: heavy dependency (torch)
    import websockets  # lazy: keeps 'bench --help' free of websockets

    from robot_dift.serve import wire  # lazy: keeps 'bench --help' free of msgpack

    p50_vs_single = {
        mode: {
            str(r["clients"]): r["latency_ms"]["p50"] / run["results"][0]["latency_ms"]["p50"]
            for r in run["results"]
        }
        for mode, run in runs.items()
    }
    report = {
        "benchmark": "server_load",
        "config": asdict(config),
        "policy": {
            k: metadata.get(k)
            for k in ("policy_name", "camera_names", "image_size", "n_obs_steps", "horizon", "use_state")
        },
        "request_bytes": len(wire.packb(observation_for(metadata, np.random.default_rng(0)))),
        "machine": {
            **describe_machine("platform", "python", "cpu_count", "torch", "cpu_capability", "native_bf16"),
            "server_torch_threads": config.torch_threads or torch.get_num_threads(),
            "websockets": websockets.__version__,
            "msgpack": ".".join(map(str, msgpack.version)),
            "transport": f"loopback {HOST}, server in its own process, clients as threads of one process",
            # other work on the machine inflates latency: os.getloadavg() around the run (and per level)
            "loadavg_before": load_before,
            "loadavg_after": load_average(),
        },
        "runs": runs,
        "comparison": _comparison(runs),
        "p50_vs_one_client": p50_vs_single,
    }
    if hostile is not None:
        report["hostile"] = hostile
    return report


def format_table(report: dict[str, Any]) -> str:
    c, pol, m = report["config"], report["policy"], report["machine"]
    what = (
        f"dummy policy, {c['compute_ms']:g} ms {c['cost_kind']} per forward"
        if c["policy"] == "dummy"
        else f"{pol['policy_name']} ({c['policy']}, {c['dtype']}), To={pol['n_obs_steps']}, H={pol['horizon']}"
    )
    lines = [
        f"policy server load: {what}; {len(pol['camera_names'])} x {pol['image_size']} px images "
        f"({report['request_bytes'] / 1024:.0f} KiB/request), {c['requests_per_client']} requests per client",
        f"{m['cpu_count']} CPUs, server torch threads {m['server_torch_threads']}, load average (1/5/15 min) "
        f"{'/'.join(f'{x:.1f}' for x in m['loadavg_before'])} -> {'/'.join(f'{x:.1f}' for x in m['loadavg_after'])}",
    ]
    runs = report["runs"]
    for mode, run in runs.items():
        s = run["server"]
        lines.append(f"\n{mode} (max_batch={s['max_batch']}, batch_wait_ms={s['batch_wait_ms']:g})")
        cols = (
            f"{'clients':>7} {'req/s':>7} {'p50 ms':>8} {'p90 ms':>8} {'p99 ms':>8} {'p50/1cl':>7} "
            f"{'batch':>5} {'forward p50':>11} {'queue p50':>9} {'load':>9}"
        )
        lines += [cols, "-" * len(cols)]
        base = run["results"][0]["latency_ms"]["p50"]
        for r in run["results"]:
            lat = r["latency_ms"]
            lines.append(
                f"{r['clients']:>7} {r['throughput_rps']:>7.1f} {lat['p50']:>8.1f} {lat['p90']:>8.1f} "
                f"{lat['p99']:>8.1f} {lat['p50'] / base:>7.2f} {r['batch_size_mean']:>5.1f} "
                f"{r['server_infer_ms_p50']:>11.1f} {r['server_queue_ms_p50']:>9.1f} "
                f"{r['loadavg_1min'][0]:>4.1f}-{r['loadavg_1min'][1]:<4.1f}"
            )
    if report["comparison"]:
        lines.append("\nbatched / unbatched")
        cols = f"{'clients':>7} {'req/s':>15} {'ratio':>6} {'p50 ms':>15} {'ratio':>6} {'p99 ms':>15} {'ratio':>6}"
        lines += [cols, "-" * len(cols)]
        for r in report["comparison"]:
            rps, p50, p99 = r["rps"], r["p50_ms"], r["p99_ms"]
            lines.append(
                f"{r['clients']:>7} {rps['unbatched']:>7.1f}/{rps['batched']:<7.1f} {r['rps_ratio']:>6.2f} "
                f"{p50['unbatched']:>7.1f}/{p50['batched']:<7.1f} {r['p50_ratio']:>6.2f} "
                f"{p99['unbatched']:>7.1f}/{p99['batched']:<7.1f} {r['p99_ratio']:>6.2f}"
            )
    lines.append(
        "p50/1cl = p50 latency over the one-client p50 of the same mode; batch = mean rows per forward"
    )
    if "hostile" in report:
        h = report["hostile"]
        lines.append(
            f"\nhostile messages (~{h['max_message_bytes'] / 2**20:.0f} MiB each, x{h['repeats']}): probe round trip "
            f"p50 {h['probe_round_trip_ms_p50_before']:.1f} ms before, max {h['probe_round_trip_ms_max_during_bombs']:.1f} "
            f"ms during; server peak RSS growth {h['server_peak_growth_mib']:.0f} MiB"
        )
        cols = f"{'message':<22} {'MiB':>5} {'reply ms':>8} {'reply B':>7} {'probe max ms':>12}"
        lines += [cols, "-" * len(cols)]
        for r in h["messages"]:
            probe = r["probe_round_trip_ms_max"]
            lines.append(
                f"{r['message']:<22} {r['bytes'] / 2**20:>5.1f} {r['reply_ms_max']:>8.1f} {r['reply_bytes']:>7} "
                f"{f'{probe:.1f}' if probe is not None else '-':>12}"
            )
    return "\n".join(lines)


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
        "--policy",
        default="tiny",
        help="tiny (default: a tiny random-weight RobotDiftPolicy saved and loaded by the server), dummy, "
        "or a saved policy folder",
    )
    p.add_argument("--dtype", choices=PRECISIONS, default="fp32", help="served dtype (not dummy)")
    p.add_argument(
        "--clients", type=_int_list, default=(1, 2, 4, 8), help="concurrent client counts (default 1,2,4,8)"
    )
    p.add_argument(
        "--requests", type=int, default=30, help="timed requests per client at each level (default 30)"
    )
    p.add_argument(
        "--warmup", type=int, default=3, help="untimed requests per client before each level (default 3)"
    )
    p.add_argument(
        "--rounds",
        type=int,
        default=3,
        help="split each level's requests into this many rounds, interleaving the modes (default 3)",
    )
    p.add_argument("--max-batch", type=int, default=8, help="the batched mode's --max-batch (default 8)")
    p.add_argument(
        "--batch-wait-ms", type=float, default=5.0, help="the batched mode's --batch-wait-ms (default 5)"
    )
    p.add_argument(
        "--batched-only", action="store_true", help="skip the unbatched (--max-batch 1) comparison"
    )
    p.add_argument("--hostile", action="store_true", help="also measure the stall hostile messages cause")
    p.add_argument(
        "--compute-ms", type=float, default=20.0, help="dummy: fixed cost of one forward, ms (default 20)"
    )
    p.add_argument(
        "--cost-kind",
        choices=("sleep", "spin"),
        default="sleep",
        help="dummy: sleep = the forward waits (GPU-like, default); spin = it keeps a CPU core busy",
    )
    p.add_argument(
        "--image-size", type=int, default=224, help="dummy: square image side per camera (default 224)"
    )
    p.add_argument("--cameras", default="corner,gripperPOV", help="dummy: comma-separated camera names")
    p.add_argument("--no-state", action="store_true", help="dummy: send no proprioceptive state")
    p.add_argument(
        "--torch-threads",
        type=int,
        default=None,
        help="torch threads in the server process (default: torch's)",
    )
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")


def run(args: argparse.Namespace) -> int:
    config = ServerLoadConfig(
        clients=args.clients,
        requests_per_client=args.requests,
        warmup_per_client=args.warmup,
        policy=args.policy,
        dtype=args.dtype,
        max_batch=args.max_batch,
        batch_wait_ms=args.batch_wait_ms,
        compare_unbatched=not args.batched_only,
        compute_ms=args.compute_ms,
        cost_kind=args.cost_kind,
        image_size=args.image_size,
        cameras=tuple(args.cameras.split(",")),
        use_state=not args.no_state,
        hostile=args.hostile,
        torch_threads=args.torch_threads,
        rounds=args.rounds,
    )
    report = run_benchmark(config, show_progress=not args.no_progress)
    report["command"] = command_line(args)
    write_json_atomic(args.out, report, fsync=False)
    print(format_table(report))
    print(f"wrote {args.out}")
    return 0


def register_cli(subparsers: argparse._SubParsersAction) -> None:
    """Adds `load` to the benchmark command's subparsers (`robot-dift bench load`)."""
    p = subparsers.add_parser(
        "load",
        help="policy server throughput and latency under concurrent clients",
        description=__doc__.split("\n\n", 1)[0],
    )
    add_arguments(p)
    p.set_defaults(func=run)


def main(argv: list[str] | None = None) -> int:
    return bench_main("load", argv)


if __name__ == "__main__":
    sys.exit(main())
