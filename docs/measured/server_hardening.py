"""Long ndarray dtypes against the policy server, before and after the dtype check.

    PYTHONPATH=src python docs/measured/server_hardening.py --before-rev 001ef66 \
        --out docs/measured/server_hardening.json           # writes .json and .md beside it

The server (the dummy policy, 2 x 64 px cameras, compute 0) runs in its own process; a probe client
in another process re-plans continuously; this process sends each message several times and waits
for the reply. "before" is the server with `src/robot_dift/serve/wire.py` as it was at
`--before-rev` (dtype strings went to np.dtype unchecked), "after" the working tree; nothing else
differs (the same server.py; keepalive pings off on every side, so a stalled server keeps its clients).
The server records, in its decode thread, the wall and CPU time of
each message's decode (structural scan, msgpack, descriptor checks: where the dtype is refused).
Per message: that server time, the sender's round trip, and the probe's worst round trip among those
overlapping it, beside the probe's p50 before any message; the server's peak memory growth. The
last message is a control: 16 MiB under a plain dtype, refused after decoding (a camera is
missing), what moving 16 MiB through the server costs whatever its dtype.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import multiprocessing as mp
import os
import signal
import subprocess
import sys
import time
import types
from pathlib import Path

import msgpack
import numpy as np

REPO = Path(__file__).resolve().parents[2]
HOST = "127.0.0.1"
SIZE = 64
CAMS = ("corner", "gripperPOV")
MAX_MESSAGE = 16 * 2**20


def dtype_message(dtype: str | bytes) -> bytes:
    """A request whose first camera is a valid (64, 64, 3) uint8 array but for its dtype string."""
    descriptor = {
        b"__ndarray__": True,
        b"data": bytes(SIZE * SIZE * 3),
        b"dtype": dtype,
        b"shape": [SIZE, SIZE, 3],
    }
    return msgpack.packb({"images": {CAMS[0]: descriptor}, "prompt": "x"}, use_bin_type=True)


MESSAGES = {  # name -> (message, what it is)
    "fields_64KiB_str": (dtype_message("u1," * (2**16 // 3)), "`u1,u1,...` as a 64 KiB str"),
    "shape_64KiB_str": (dtype_message("(" + "1," * (2**15 - 3) + ")u1"), "`(1,1,...)u1` as a 64 KiB str"),
    "shape_2MiB_bin": (dtype_message(b"(" + b"1," * (2**20 - 3) + b")u1"), "`(1,1,...)u1` as a 2 MiB bin"),
    "fields_16MiB_bin": (dtype_message(b"u1," * ((MAX_MESSAGE - 2**14) // 3)), "`u1,u1,...` as a 16 MiB bin"),
    # the control: a 16 MiB message with a plain dtype, refused after decoding (its request lacks a
    # camera); what moving 16 MiB through the server costs whatever its dtype
    "control_16MiB_image": (
        msgpack.packb(
            {
                "images": {
                    CAMS[0]: {
                        b"__ndarray__": True,
                        b"data": bytes(MAX_MESSAGE - 2**14),
                        b"dtype": "|u1",
                        b"shape": [MAX_MESSAGE - 2**14],
                    }
                },
                "prompt": "x",
            },
            use_bin_type=True,
        ),
        "control: a 16 MiB `|u1` array, plain dtype, refused after decoding (a camera missing)",
    ),
}


def _server(wire_source: str | None, records, port_pipe) -> None:
    """Child: serve the dummy policy, with `wire_source` as robot_dift.serve.wire when given."""
    if wire_source is not None:  # the old wire module, installed before the server imports it
        import robot_dift.serve

        module = types.ModuleType("robot_dift.serve.wire")
        module.__file__ = "<wire.py at --before-rev>"
        sys.modules["robot_dift.serve.wire"] = module
        exec(compile(wire_source, module.__file__, "exec"), module.__dict__)
        robot_dift.serve.wire = module
    from robot_dift.serve.dummy import DummyPolicy, DummyPolicyConfig
    from robot_dift.serve.server import PolicyServer, ServerConfig

    server = PolicyServer(
        DummyPolicy(DummyPolicyConfig(camera_names=CAMS, image_size=SIZE)), ServerConfig(ping_interval_s=None)
    )
    decode = server._decode

    def timed_decode(message: bytes):
        t0, c0 = time.perf_counter(), time.thread_time()
        try:
            return decode(message)
        finally:
            records.put((len(message), (time.perf_counter() - t0) * 1000, (time.thread_time() - c0) * 1000))

    server._decode = timed_decode

    async def main() -> None:
        loop = asyncio.get_running_loop()
        stop = loop.create_future()
        loop.add_signal_handler(signal.SIGTERM, lambda: stop.done() or stop.set_result(None))
        await server.run(HOST, 0, stop, on_ready=port_pipe.send)

    asyncio.run(main())


def _probe(port: int, stop, ready, log) -> None:
    """Child: re-plan continuously; (start, end) perf_counter (CLOCK_MONOTONIC: shared) of each.
    No keepalive pings: a stalled server would otherwise end the connection after ~40 s."""
    from websockets.sync.client import connect

    from robot_dift.serve import wire

    rng = np.random.default_rng(0)
    obs = {"images": {c: rng.integers(0, 256, (SIZE, SIZE, 3), dtype=np.uint8) for c in CAMS}, "prompt": "x"}
    request = wire.packb(obs)
    out = []
    with connect(f"ws://{HOST}:{port}", compression=None, max_size=None, ping_interval=None) as ws:
        ws.recv(timeout=60)
        while not stop.is_set():
            t0 = time.perf_counter()
            ws.send(request)
            assert "actions" in wire.unpackb(ws.recv(timeout=900))
            out.append((t0, time.perf_counter()))
            if len(out) == 20:
                ready.set()
            time.sleep(0.005)
    log.put(out)


def _memory(pid: int) -> dict[str, float]:
    fields = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        key, _, value = line.partition(":")
        if key in ("VmRSS", "VmHWM"):
            fields[key] = int(value.split()[0]) / 1024
    return {"rss_mib": fields["VmRSS"], "peak_rss_mib": fields["VmHWM"]}


def measure(variant: str, wire_source: str | None, repeats: int, names: list[str]) -> dict:
    from websockets.sync.client import connect

    from robot_dift.bench.harness import percentile

    ctx = mp.get_context("spawn")
    records, probe_log, stop, ready = ctx.Queue(), ctx.Queue(), ctx.Event(), ctx.Event()
    receive, send = ctx.Pipe(duplex=False)
    server = ctx.Process(target=_server, args=(wire_source, records, send), daemon=True)
    server.start()
    if not receive.poll(120):
        raise RuntimeError(f"the {variant} server did not start")
    port = int(receive.recv())
    probe = ctx.Process(target=_probe, args=(port, stop, ready, probe_log), daemon=True)
    probe.start()
    try:
        if not ready.wait(180):  # the probe's steady round trip (20 of them) before any message
            raise RuntimeError("the probe did not start")
        memory_before = _memory(server.pid)
        sent = []
        with connect(
            f"ws://{HOST}:{port}", compression=None, max_size=None, open_timeout=30, ping_interval=None
        ) as ws:
            ws.recv(timeout=30)
            for name in names:
                message = MESSAGES[name][0]
                for _ in range(repeats):
                    t0 = time.perf_counter()
                    ws.send(message)
                    reply = ws.recv(timeout=900)
                    t1 = time.perf_counter()
                    sent.append((name, t0, t1, reply))
                    time.sleep(0.3)  # the probe's overlapping round trip ends
                    print(
                        f"{variant} {name}: reply after {(t1 - t0) * 1000:.0f} ms",
                        file=sys.stderr,
                        flush=True,
                    )
        time.sleep(0.5)
        memory_after = _memory(server.pid)
        stop.set()
        log = probe_log.get(timeout=120)
    finally:
        stop.set()
        probe.join(timeout=30)
        if server.is_alive():
            os.kill(server.pid, signal.SIGTERM)
            server.join(timeout=30)
    decodes = []
    while not records.empty():
        decodes.append(records.get())
    sizes = {len(MESSAGES[n][0]) for n in names}  # the probe's requests are ~24 KiB, none of these
    timed = [(w, c) for n, w, c in decodes if n in sizes]  # in the order sent (one connection)
    if len(timed) != len(sent):
        raise RuntimeError(f"{len(timed)} decode records for {len(sent)} messages")
    first = log[0][0]
    baseline = [e - s for s, e in log if e < sent[0][1]] if sent else []
    rows = []
    for name in names:
        runs = [(t0, t1, reply) for n, t0, t1, reply in sent if n == name]
        size = len(MESSAGES[name][0])
        server_ms = [timed[i] for i, x in enumerate(sent) if x[0] == name]
        overlapping = [e - s for t0, t1, _ in runs for s, e in log if e >= t0 and s <= t1]
        reply = runs[-1][2]
        error = (
            json.loads(reply)["error"] if isinstance(reply, str) else f"(not an error: {len(reply)} bytes)"
        )
        rows.append(
            {
                "message": name,
                "what": MESSAGES[name][1],
                "bytes": size,
                "repeats": len(runs),
                "server_decode_ms": [round(w, 2) for w, _ in server_ms],
                "server_decode_cpu_ms": [round(c, 2) for _, c in server_ms],
                "reply_ms": [round((t1 - t0) * 1000, 1) for t0, t1, _ in runs],
                "probe_round_trip_ms_max": round(max(overlapping) * 1000, 1) if overlapping else None,
                "probe_round_trips_overlapping": len(overlapping),
                "reply_bytes": len(reply),
                "error": error[:200],
            }
        )
    return {
        "variant": variant,
        "wire": f"git show {ARGS.before_rev}:src/robot_dift/serve/wire.py" if wire_source else "working tree",
        "probe_round_trip_ms_p50_before": round(percentile(baseline, 50) * 1000, 1) if baseline else None,
        "probe_round_trips": len(log),
        "probe_span_s": round(log[-1][1] - first, 1) if log else None,
        "server_rss_mib_before": round(memory_before["rss_mib"], 1),
        "server_peak_growth_mib": round(memory_after["peak_rss_mib"] - memory_before["rss_mib"], 1),
        "messages": rows,
    }


def table(report: dict) -> str:
    lines = [
        "| variant | message | bytes | server decode ms (wall / CPU, each send) | reply ms | probe worst round trip ms | error |",
        "|---|---|---|---|---|---|---|",
    ]
    for run in report["runs"]:
        for m in run["messages"]:
            decode = ", ".join(
                f"{w:.1f} / {c:.1f}"
                for w, c in zip(m["server_decode_ms"], m["server_decode_cpu_ms"], strict=True)
            )
            lines.append(
                f"| {run['variant']} | {m['what']} | {m['bytes']:,} | {decode} | "
                f"{', '.join(f'{x:.0f}' for x in m['reply_ms'])} | {m['probe_round_trip_ms_max']} | "
                f"{m['error'][:90]} |"
            )
    lines.append("")
    for run in report["runs"]:
        lines.append(
            f"- {run['variant']}: probe p50 before the messages {run['probe_round_trip_ms_p50_before']} ms; "
            f"server peak memory growth {run['server_peak_growth_mib']} MiB (resident {run['server_rss_mib_before']} MiB before)"
        )
    return "\n".join(lines)


def main() -> int:
    global ARGS
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--before-rev", default="001ef66", help="the commit whose wire.py is 'before'")
    p.add_argument("--repeats", type=int, default=3, help="sends of each message to the 'after' server")
    p.add_argument("--before-repeats", type=int, default=1, help="sends to the 'before' server (slow)")
    p.add_argument("--skip-before", action="store_true")
    p.add_argument("--out", type=Path, required=True, help="the JSON; the .md table goes beside it")
    ARGS = p.parse_args()

    sys.path.insert(0, str(REPO / "src"))
    from robot_dift.bench.harness import describe_machine, load_average
    from robot_dift.io_utils import write_json_atomic, write_text_atomic

    old = subprocess.run(
        ["git", "show", f"{ARGS.before_rev}:src/robot_dift/serve/wire.py"],
        cwd=REPO,
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    names = list(MESSAGES)
    load_before, t0 = load_average(2), time.perf_counter()
    runs = [measure("after", None, ARGS.repeats, names)]
    if not ARGS.skip_before:
        runs.append(measure("before", old, ARGS.before_repeats, names))
    report = {
        "command": "PYTHONPATH=src python " + " ".join([str(Path(sys.argv[0])), *sys.argv[1:]]),
        "machine": describe_machine("cpu", "cpu_capability", "cpu_count", "platform", "python", "torch"),
        "loadavg_before": load_before,
        "loadavg_after": load_average(2),
        "wall_s": round(time.perf_counter() - t0, 1),
        "when_utc": time.strftime("%Y-%m-%d %H:%M", time.gmtime()),
        "runs": runs,
    }
    write_json_atomic(ARGS.out, report)
    m = report["machine"]
    md = [
        "# Long ndarray dtypes against the policy server, before and after the dtype check",
        "",
        f"Made with `{report['command']}` on {report['when_utc']} UTC, in {report['wall_s']} s.",
        f"Machine: {m['cpu']} (torch CPU capability {m['cpu_capability']}), {m['cpu_count']} CPUs, shared "
        f"with other jobs: load average (1/5/15 min) {report['loadavg_before']} before, "
        f"{report['loadavg_after']} after.",
        "",
        (__doc__ or "").split("\n\n", 2)[2].strip(),
        "",
        table(report),
        "",
    ]
    write_text_atomic(ARGS.out.with_suffix(".md"), "\n".join(md))
    print(table(report))
    return 0


ARGS: argparse.Namespace

if __name__ == "__main__":
    sys.exit(main())
