"""Cross-session batching on one model worker thread.

The event loop never runs model code: `ModelWorker` owns the single thread that does (INTERFACES.md: one caller
at a time), so pings, handshakes and other sessions stay responsive during a long call. Requests that arrive
while the worker is busy queue up and go into the next call together. An idle worker waits at most
`batch_window_ms` for more, and only when requests have been seen to coincide (one of the last few calls held
more than one); it stops waiting once every session that holds a demo has a request in. A lone robot, or robots
whose requests never overlap, never wait. Requests with real-time chunking batch with plain ones: the model gives
each row its own guidance weights (zero for plain rows)."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Callable, ContextManager

import numpy as np

from ..protocol import ContextFlowError
from .metrics import Metrics

log = logging.getLogger("contextflow.server")


class ModelWorker:
    """The one thread that touches the model (encode_demo, sample_actions); every call runs inside `context()`
    (the served precision: bf16 autocast or nothing)."""

    def __init__(self, context: Callable[[], ContextManager] = contextlib.nullcontext) -> None:
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="contextflow-model")
        self._context = context

    def _call(self, fn: Callable[..., Any], *args: Any) -> Any:
        with self._context():
            return fn(*args)

    async def run(self, fn: Callable[..., Any], *args: Any) -> Any:
        return await asyncio.get_running_loop().run_in_executor(self._executor, self._call, fn, *args)

    def shutdown(self) -> None:
        self._executor.shutdown(wait=True, cancel_futures=True)


@dataclass
class _Pending:
    observation: dict  # the model's observation dict (INTERFACES.md)
    cache: Any  # DemoCache
    seed: int | None
    rtc: dict | None  # real-time chunking for this request (the model's per-sample dict), None: plain
    future: asyncio.Future
    enqueued: float = field(default_factory=time.perf_counter)


class Batcher:
    def __init__(
        self, policy: Any, worker: ModelWorker, metrics: Metrics, *, window_ms: float, max_batch: int,
        could_join: Callable[[], int],
    ) -> None:
        self.policy, self.worker, self.metrics = policy, worker, metrics
        self.window_s, self.max_batch = window_ms / 1000.0, max_batch
        self._could_join = could_join  # sessions that hold a demo: an upper bound on who could join
        self._recent_sizes: deque[int] = deque([1], maxlen=8)  # batch sizes of the last calls: do requests coincide?
        self._queue: asyncio.Queue[_Pending] = asyncio.Queue()
        self._task: asyncio.Task | None = None

    def start(self) -> None:
        self._task = asyncio.get_running_loop().create_task(self._run(), name="contextflow-batcher")

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            await asyncio.gather(self._task, return_exceptions=True)

    async def infer(self, observation: dict, cache: Any, seed: int | None,
                    rtc: dict | None = None) -> tuple[np.ndarray, dict[str, float]]:
        """actions float32 [H, Da] and timing; the caller bounds the wait (a timed-out request is skipped)."""
        item = _Pending(observation, cache, seed, rtc, asyncio.get_running_loop().create_future())
        self._queue.put_nowait(item)
        return await item.future

    async def _gather(self) -> list[_Pending]:
        batch = [await self._queue.get()]
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.window_s
        expected = self._could_join() if max(self._recent_sizes) > 1 else 1
        while len(batch) < self.max_batch:
            if not self._queue.empty():
                batch.append(self._queue.get_nowait())
                continue
            remaining = deadline - loop.time()
            if remaining <= 0 or len(batch) >= expected:
                break
            try:
                batch.append(await asyncio.wait_for(self._queue.get(), remaining))
            except asyncio.TimeoutError:
                break
        self._recent_sizes.append(len(batch))
        return [p for p in batch if not p.future.done()]  # timed out while queued: skip

    async def _run(self) -> None:
        while True:
            batch = await self._gather()
            if not batch:
                continue
            started = time.perf_counter()
            try:
                results = await self.worker.run(self._sample, batch)
            except Exception:  # one bad request must not fail its neighbours: retry them one by one
                log.exception("batch of %d failed; retrying one by one", len(batch))
                results = []
                for p in batch:
                    try:
                        results.extend(await self.worker.run(self._sample, [p]))
                    except Exception as exc:
                        results.append(exc)
            model_ms = (time.perf_counter() - started) * 1e3
            self.metrics.batch_size.observe(len(batch))
            self.metrics.model_latency.observe(model_ms / 1e3, "infer")
            for p, result in zip(batch, results):
                if p.future.done():
                    continue
                if isinstance(result, BaseException):
                    p.future.set_exception(result)
                else:
                    timing = {"infer_ms": model_ms, "queue_ms": (started - p.enqueued) * 1e3, "batch_size": len(batch)}
                    p.future.set_result((result, timing))

    def _sample(self, batch: list[_Pending]) -> list[np.ndarray | BaseException]:
        # Runs on the worker thread.
        noise = self.policy.make_noise([p.seed for p in batch])
        rtc = [p.rtc for p in batch]
        actions = self.policy.sample_actions([p.observation for p in batch], [p.cache for p in batch], noise=noise,
                                             rtc=rtc if any(r is not None for r in rtc) else None)
        out: list[np.ndarray | BaseException] = []
        for row in np.asarray(actions, dtype=np.float32):
            if np.isfinite(row).all():
                out.append(np.ascontiguousarray(row))
            else:  # never hand a robot NaN
                out.append(ContextFlowError("the model produced non-finite actions", code="internal"))
        return out
