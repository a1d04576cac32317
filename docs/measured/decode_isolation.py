"""Where to decode: the event-loop stall while one 16 MiB container bomb decodes, by where and how.

    PYTHONPATH=src python docs/measured/decode_isolation.py > docs/measured/decode_isolation.txt

A ticker coroutine on the loop records its worst gap while one message is decoded on the loop, in a
thread (msgpack holds the GIL), in a process, or in a thread behind the structural-limit scan.
"""

import asyncio
import concurrent.futures as cf
import resource
import time

import numpy as np

from robot_dift.serve import wire

N = 16 * 2**20 - 1024


def arr(n):
    return b"\xdd" + n.to_bytes(4, "big")


BOMBS = {"empty_arrays": arr(N) + b"\x90" * N, "small_maps": arr(N // 4) + b"\x81\xa1a\xc0" * (N // 4)}
LEGIT = wire.packb(
    {
        "images": {c: np.zeros((224, 224, 3), np.uint8) for c in "ab"},
        "prompt": "x",
        "state": np.zeros(7, np.float32),
    }
)
LIM = wire.WireLimits(max_bin_len=16 * 2**20)


def unlimited(data):
    try:
        return type(wire.unpackb(data, limits=None)).__name__
    except wire.WireError as e:
        return str(e)[:40]


def limited(data):
    try:
        return type(wire.unpackb(data, limits=LIM)).__name__
    except wire.WireError as e:
        return str(e)[:40]


def unlimited_discard(data):
    unlimited(data)
    return None


async def lag_during(make_coro):
    stop = False
    worst = 0.0

    async def ticker():
        nonlocal worst
        last = time.perf_counter()
        while not stop:
            await asyncio.sleep(0.001)
            now = time.perf_counter()
            worst = max(worst, now - last)
            last = now

    t = asyncio.create_task(ticker())
    await asyncio.sleep(0.05)
    t0 = time.perf_counter()
    r = await make_coro()
    dt = time.perf_counter() - t0
    stop = True
    await t
    return worst * 1000, dt * 1000, r


async def main():
    thread = cf.ThreadPoolExecutor(1)
    proc = cf.ProcessPoolExecutor(1)
    loop = asyncio.get_running_loop()
    await loop.run_in_executor(proc, limited, LEGIT)  # start the worker
    for name, data in BOMBS.items():
        for mode, fn in [
            ("loop, no limits", lambda d=data: asyncio.sleep(0, unlimited(d))),
            ("thread, no limits", lambda d=data: loop.run_in_executor(thread, unlimited, d)),
            ("process, no limits", lambda d=data: loop.run_in_executor(proc, unlimited_discard, d)),
            ("thread + limits", lambda d=data: loop.run_in_executor(thread, limited, d)),
        ]:
            worst, dt, r = await lag_during(fn)
            print(
                f"{name:13s} {mode:20s} loop stall max {worst:8.1f} ms, decode {dt:8.1f} ms  {r}", flush=True
            )
    # cost per legitimate 300 KB request
    for mode, fn in [
        ("thread + limits", lambda: loop.run_in_executor(thread, wire.unpackb, LEGIT, LIM)),
        ("process + limits", lambda: loop.run_in_executor(proc, wire.unpackb, LEGIT, LIM)),
    ]:
        ts = []
        for _ in range(50):
            t0 = time.perf_counter()
            await fn()
            ts.append((time.perf_counter() - t0) * 1000)
        print(f"legit {len(LEGIT) / 1024:.0f} KiB {mode:18s} p50 {np.median(ts):.2f} ms")
    print("maxrss", resource.getrusage(resource.RUSAGE_SELF).ru_maxrss // 1024, "MB")


if __name__ == "__main__":
    asyncio.run(main())
