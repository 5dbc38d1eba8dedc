"""Cross-session batching on one model worker thread.

The event loop never runs model code: `ModelWorker` owns the single thread that does (INTERFACES.md: one caller
at a time), so pings, handshakes and other sessions stay responsive during a long call. Requests that arrive
while the worker is busy queue up and go into the next call together. An idle worker waits at most
`batch_window_ms` for more, and only when requests have been seen to coincide (one of the last few calls held
more than one); it stops waiting once every session that holds a demo has a request in. A lone robot, or robots
whose requests never overlap, never wait. Requests with real-time chunking batch with plain ones: the model gives
each row its own guidance weights (zero for plain rows).

One exception to "never on the loop": a lone request (batches have been of one lately) whose model calls are short
(`inline_max_ms`) runs on the event loop thread itself, when the worker is idle. Handing it to the worker and back
costs two thread wake-ups (waking an idle vCPU is slow on a VM: docs/SERVING.md) and the loop has
nothing else to do meanwhile; other sessions' frames wait at most one short call. Once requests coincide, calls go
back to the worker so the loop keeps parsing the next batch while the model runs."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import threading
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, AsyncIterator, Callable, ContextManager

import numpy as np

from ..model.policy import NonFiniteActions
from ..protocol import ContextFlowError
from .metrics import Metrics

log = logging.getLogger("contextflow.server")

# After a model call, work that yielded to it resumes this much later: the replies of the call (a few loop steps:
# deliver, encode, write) go out first, instead of queueing behind every session that was held back.
_REPLIES_FIRST_S = 0.002


class RateLimitedLog:
    """At most one log record per `every_s` for a kind of failure, with how many were left out since the last:
    a client that makes every batch fail must not fill the log (or spend the loop on tracebacks)."""

    def __init__(self, every_s: float = 10.0) -> None:
        self.every_s = every_s
        self._last: dict[str, float] = {}
        self._left_out: dict[str, int] = {}

    def __call__(self, kind: str, msg: str, *args: Any, exc_info: bool = False) -> None:
        now = time.monotonic()
        if now - self._last.get(kind, -math.inf) < self.every_s:
            self._left_out[kind] = self._left_out.get(kind, 0) + 1
            return
        left_out, self._left_out[kind], self._last[kind] = self._left_out.get(kind, 0), 0, now
        suffix = f" ({left_out} more like it in the last {self.every_s:g} s not logged)" if left_out else ""
        log.error(msg + suffix, *args, exc_info=exc_info)


class ModelWorker:
    """The one thread that touches the model (encode_demo, sample_actions); every call runs inside `context()`
    (the served precision: bf16 autocast or nothing).

    The model's Python shares the interpreter lock with the event loop: every torch op releases it and must take
    it back, and a busy loop holds it for up to the switch interval (5 ms) each time, so a call of ~2,800 ops
    slowed from 24 ms to 3 s beside a loop answering 4,500 cheap requests a second (docs/SERVING.md, issue 37).
    Work that does not need the model runs `between_calls()`: one at a time, when no call runs, so the call keeps
    the lock and a robot's next request waits behind one cheap request, not one per chatty session."""

    def __init__(self, context: Callable[[], ContextManager] = contextlib.nullcontext) -> None:
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="contextflow-model")
        self._context = context
        self._busy = threading.Lock()  # held by whoever calls the model: one caller at a time (INTERFACES.md)
        self._running = 0  # calls handed to the thread and not yet back
        self._idle = asyncio.Event()
        self._idle.set()
        self._last_call_s = 0.0
        self._single_file = asyncio.Lock()  # work between calls goes one at a time

    def _call(self, fn: Callable[..., Any], *args: Any) -> Any:
        with self._busy, self._context():
            return fn(*args)

    async def run(self, fn: Callable[..., Any], *args: Any) -> Any:
        self._running += 1
        self._idle.clear()
        started = time.perf_counter()
        try:
            return await asyncio.get_running_loop().run_in_executor(self._executor, self._call, fn, *args)
        finally:
            self._last_call_s = time.perf_counter() - started
            self._running -= 1
            if not self._running:  # a moment later, so the call's replies go out before the work that yielded
                asyncio.get_running_loop().call_later(_REPLIES_FIRST_S, self._wake)

    def _wake(self) -> None:
        if not self._running:
            self._idle.set()

    @contextlib.asynccontextmanager
    async def between_calls(self, longest_s: float = 1.0) -> AsyncIterator[None]:
        """Run the body after the other work between calls, and once no call runs on the thread. Each wait is
        bounded: for its turn `longest_s` (a body whose peer does not read holds no one back longer), for the call
        about one call's length (the last one's, within `longest_s`), however busy the model."""
        turn = False
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(longest_s):
                turn = await self._single_file.acquire()
        try:
            if self._running:
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(self._idle.wait(), min(longest_s, max(0.001, 1.5 * self._last_call_s)))
            yield
        finally:
            if turn:
                self._single_file.release()

    async def yield_to_model(self) -> None:
        """Wait as `between_calls()` does, for work that follows elsewhere (a gRPC call's answer)."""
        async with self.between_calls():
            pass

    def run_here(self, fn: Callable[..., Any], *args: Any) -> tuple[bool, Any]:
        """Call fn on this thread if the model is free: (True, result); (False, None) while the worker is busy
        (e.g. encoding a demo), and the caller should queue the call with run() instead."""
        if not self._busy.acquire(blocking=False):
            return False, None
        try:
            with self._context():
                return True, fn(*args)
        finally:
            self._busy.release()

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


# A model call's results (one per request), when it started, its ms, and the thread it ran on ("loop" | "worker").
_Outcome = tuple[list, float, float, str]


class Batcher:
    def __init__(
        self, policy: Any, worker: ModelWorker, metrics: Metrics, *, window_ms: float, max_batch: int,
        could_join: Callable[[], int], inline_max_ms: float = 0.0,
    ) -> None:
        self.policy, self.worker, self.metrics = policy, worker, metrics
        self.window_s, self.max_batch = window_ms / 1000.0, max_batch
        self.inline_max_ms = inline_max_ms
        # The model's ms in the last calls; the first call goes to the worker and tells how long calls take. The
        # shortest is what a call costs: a busy loop slows calls on the worker (they wait for the interpreter lock),
        # and judging by those would keep calls off the loop, where they would be faster, for good.
        self._recent_ms: deque[float] = deque([math.inf], maxlen=8)
        self._idle = True  # the batcher task waits on an empty queue: no batch is being gathered or run
        self._could_join = could_join  # sessions that hold a demo: an upper bound on who could join
        self._recent_sizes: deque[int] = deque([1], maxlen=8)  # batch sizes of the last calls: do requests coincide?
        self._queue: asyncio.Queue[_Pending] = asyncio.Queue()
        self._task: asyncio.Task | None = None
        self._log = RateLimitedLog()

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
        if self._idle and self._queue.empty() and self._could_join() == 1:
            # The only session that could infer, and the batcher idle: it would take this request alone and run it
            # inline, so run it here and spare the two task switches through the queue. (With more sessions the
            # queue stays in the way: requests that pile up while an inline call blocks the loop must batch.)
            out = self._run_inline([item])
            if out is not None:
                self._recent_sizes.append(1)
                self._deliver([item], out)
                return await item.future
        self._queue.put_nowait(item)
        return await item.future

    def _run_inline(self, batch: list[_Pending]) -> _Outcome | None:
        """The model call on the loop thread when inline calls are due (one short request, batches of one lately)
        and the model is free; None when the call must go to the worker."""
        if len(batch) != 1 or max(self._recent_sizes) != 1 or min(self._recent_ms) >= self.inline_max_ms:
            return None
        ran, out = self.worker.run_here(self._sample, batch)
        return (*out, "loop") if ran else None

    async def _gather(self) -> list[_Pending]:
        batch = [await self._queue.get()]
        self._idle = False  # from here until _run has delivered: items may sit in `batch`, out of the queue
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
            try:
                if batch:
                    self._deliver(batch, await self._call(batch))
            finally:
                self._idle = True

    async def _call(self, batch: list[_Pending]) -> _Outcome:
        """The model call for one batch, inline or on the worker (see the module docstring). Non-finite rows are not
        failures (`_sample` answers them); a batch that raises (a bug) is retried one request at a time, so one bad
        request does not fail its neighbours, and its traceback is logged at most every 10 s."""
        try:
            out = self._run_inline(batch)
            if out is not None:
                return out
            return (*await self.worker.run(self._sample, batch), "worker")
        except Exception:
            self._log("batch", "batch of %d failed; retrying one by one", len(batch), exc_info=True)
        results, started, model_ms = [], time.perf_counter(), 0.0
        for p in batch:
            try:
                row, _, ms = await self.worker.run(self._sample, [p])
                results.extend(row)
                model_ms += ms
            except Exception as exc:
                results.append(exc)
        return results, started, model_ms, "worker"

    def _deliver(self, batch: list[_Pending], outcome: _Outcome) -> None:
        results, started, model_ms, thread = outcome
        self._recent_ms.append(model_ms)
        for p, result in zip(batch, results):
            if p.future.done():
                continue
            if isinstance(result, BaseException):
                p.future.set_exception(result)
            else:
                timing = {"infer_ms": model_ms, "queue_ms": (started - p.enqueued) * 1e3, "batch_size": len(batch)}
                p.future.set_result((result, timing))
        # The metrics once the replies have gone out: scheduled after the waiting handlers (or, inline, after this
        # handler's send). Code run right after a model call is slow on a VM (docs/SERVING.md), so nothing
        # that can wait runs before a reply.
        asyncio.get_running_loop().call_soon(self._account, thread, len(batch), model_ms)

    def _account(self, thread: str, size: int, model_ms: float) -> None:
        self.metrics.model_calls.inc(thread)
        self.metrics.batch_size.observe(size)
        self.metrics.model_latency.observe(model_ms / 1e3, "infer")

    def _sample(self, batch: list[_Pending]) -> tuple[list[np.ndarray | BaseException], float, float]:
        """(one result per request, when the model call started, its ms): the model's own time, no handoffs."""
        started = time.perf_counter()
        noise = self.policy.make_noise([p.seed for p in batch])
        rtc = [p.rtc for p in batch]
        bad: list[int] = []
        try:
            actions = self.policy.sample_actions([p.observation for p in batch], [p.cache for p in batch],
                                                 noise=noise, rtc=rtc if any(r is not None for r in rtc) else None)
        except NonFiniteActions as exc:  # the model's guard: never hand a robot NaN; the other rows are answers
            actions, bad = exc.actions, exc.rows
            self._log("non_finite", "%s (answered with an `internal` error each)", exc)
        out: list[np.ndarray | BaseException] = [np.ascontiguousarray(row, dtype=np.float32) for row in actions]
        for i in bad:
            out[i] = ContextFlowError("the model produced non-finite actions for this request", code="internal")
        return out, started, (time.perf_counter() - started) * 1e3
