"""One thread owns the policy; requests that arrive while it runs go into one batched forward.

    batcher = PlanBatcher(policy, max_batch=8, batch_wait_ms=5.0, expected=lambda: n_connections)
    task = asyncio.create_task(batcher.run())
    result = await batcher.plan(history, prompt, generator)     # (H, Da) float32 for this row

Every plan request is a row: its connection's `ObservationHistory`, its prompt and its
generator. The batcher takes every queued row (at most `max_batch`) as soon as the policy thread
is free; when fewer rows are queued than connections could send, it first waits up to
`batch_wait_ms` for more (a lone robot never waits). The rows go through ONE
`plan_trajectories(policy, histories, prompts, generators)` call in the policy thread, so the event
loop keeps serving meanwhile. Each row draws its noise from its own generator (the head samples
row b's initial noise from generator b alone), so a row's actions do not depend on what it was
batched with, beyond float rounding (~1e-6).

A row whose waiter is cancelled before its forward starts (the server cancels it when the client
disconnects) is dropped when the batch is formed: it never reaches the policy (`rows_dropped`).
A row's history is not touched while its plan runs: a connection sends its next request only
after this reply. Faults stay with their senders: when a batched forward raises, each row is
planned again alone, so only the rows that fail alone get the error; a row whose actions are not
finite fails alone.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import logging
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from robot_dift.policy.history import ObservationHistory
from robot_dift.policy.inference import plan_trajectories

logger = logging.getLogger(__name__)


@dataclass
class PlanResult:
    trajectory: np.ndarray  # (H, Da) float32
    queue_ms: float  # from submission to the start of the forward that planned this row
    infer_ms: float  # that forward's duration
    batch_size: int  # rows in that forward


@dataclass
class _Row:
    history: ObservationHistory
    prompt: str
    generator: torch.Generator | None
    future: asyncio.Future
    submitted: float = field(default_factory=time.perf_counter)


class PlanBatcher:
    def __init__(
        self,
        policy: Any,
        horizon: int,
        action_dim: int,
        max_batch: int = 8,
        batch_wait_ms: float = 5.0,
        expected: Callable[[], int] = lambda: 1,
    ) -> None:
        if max_batch < 1 or batch_wait_ms < 0:
            raise ValueError(
                f"need max_batch >= 1 and batch_wait_ms >= 0, got {max_batch=}, {batch_wait_ms=}"
            )
        self.policy = policy
        self.shape = (horizon, action_dim)
        self.max_batch = max_batch
        self.batch_wait_s = batch_wait_ms / 1000
        self.expected = expected  # how many rows could be submitted at most right now (open connections)
        self.executor = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="robot-dift-policy")
        self._rows: deque[_Row] = deque()
        self._arrived: asyncio.Event | None = None
        self.forwards = 0  # batched policy calls
        self.rows_computed = 0  # rows sent into a forward
        self.rows_planned = 0  # rows whose result reached a waiter
        self.rows_dropped = 0  # rows whose waiter was gone (client disconnected) before their forward

    async def plan(
        self, history: ObservationHistory, prompt: str, generator: torch.Generator | None
    ) -> PlanResult:
        """Queue one row and wait for its result (raises what planning it alone raised)."""
        if self._arrived is None:
            raise RuntimeError("PlanBatcher.run() is not running")
        row = _Row(history, prompt, generator, asyncio.get_running_loop().create_future())
        self._rows.append(row)
        self._arrived.set()
        return await row.future

    async def run(self) -> None:
        """The batching loop; runs until cancelled."""
        self._arrived = asyncio.Event()
        loop = asyncio.get_running_loop()
        try:
            while True:
                while not self._rows:
                    self._arrived.clear()
                    await self._arrived.wait()
                deadline = loop.time() + self.batch_wait_s
                while len(self._rows) < min(self.max_batch, self.expected()):
                    remaining = deadline - loop.time()
                    if remaining <= 0:
                        break
                    self._arrived.clear()
                    try:
                        await asyncio.wait_for(self._arrived.wait(), remaining)
                    except TimeoutError:
                        break
                rows = []
                while self._rows and len(rows) < self.max_batch:
                    row = self._rows.popleft()
                    if row.future.done():  # its waiter was cancelled (the client left): no forward
                        self.rows_dropped += 1
                    else:
                        rows.append(row)
                if rows:
                    await self._forward(loop, rows)
        finally:
            self._arrived = None
            for row in self._rows:
                if not row.future.done():
                    row.future.set_exception(RuntimeError("the server is shutting down"))
            self._rows.clear()
            self.executor.shutdown(wait=False, cancel_futures=True)

    async def _forward(self, loop: asyncio.AbstractEventLoop, rows: list[_Row]) -> None:
        start = time.perf_counter()
        try:
            outcomes = await loop.run_in_executor(self.executor, self._plan_rows, rows)
        except Exception as err:  # _plan_rows reports per row; this is a fault of the batcher itself
            outcomes = [err] * len(rows)
        infer_ms = (time.perf_counter() - start) * 1000
        self.forwards += 1
        self.rows_computed += len(rows)
        for row, outcome in zip(rows, outcomes, strict=True):
            if row.future.done():
                continue
            if isinstance(outcome, BaseException):
                row.future.set_exception(outcome)
            else:
                self.rows_planned += 1
                row.future.set_result(
                    PlanResult(outcome, (start - row.submitted) * 1000, infer_ms, len(rows))
                )

    # -- the policy thread -----------------------------------------------------------------------
    def _plan_rows(self, rows: list[_Row]) -> list[np.ndarray | BaseException]:
        """(H, Da) per row, or the exception planning that row alone raised."""
        states = [r.generator.get_state() if r.generator is not None else None for r in rows]
        try:
            return self._check(self._call(rows), len(rows))
        except Exception as err:
            if len(rows) == 1:
                return [err]
            logger.warning("a batched forward of %d rows raised %r; planning each row alone", len(rows), err)
        out: list[np.ndarray | BaseException] = []
        for row, state in zip(rows, states, strict=True):
            if state is not None:  # the failed call may have drawn noise: draw it again, as alone
                row.generator.set_state(state)
            try:
                out.extend(self._check(self._call([row]), 1))
            except Exception as err:
                out.append(err)
        return out

    def _call(self, rows: list[_Row]) -> Any:
        generators = [r.generator for r in rows]
        return plan_trajectories(
            self.policy,
            [r.history for r in rows],
            [r.prompt for r in rows],
            None if any(g is None for g in generators) else generators,
        )

    def _check(self, trajectory: Any, n: int) -> list[np.ndarray | BaseException]:
        want = (n, *self.shape)
        shape = tuple(getattr(trajectory, "shape", ()))
        if shape != want:
            raise RuntimeError(
                f"policy returned {type(trajectory).__name__} of shape {shape}; plan / predict_trajectory "
                f"must give (B, H, Da) = {want}"
            )
        if isinstance(trajectory, torch.Tensor):
            trajectory = trajectory.detach().float().cpu().numpy()
        actions = np.asarray(trajectory, dtype=np.float32)  # (B, H, Da)
        return [
            a
            if np.isfinite(a).all()
            else RuntimeError(
                "policy produced non-finite actions (NaN or inf); refusing to send them to a robot"
            )
            for a in actions
        ]
