"""`ChunkExecutor`: one action per control step from action chunks.

The policy predicts H actions at once. Modes:
- `sync` (default): execute a chunk open-loop for `replan_every` steps, then ask again and wait for the answer (how
  pi0-style policies are evaluated: LIBERO replans every 5). With `ensemble_decay` set, every chunk that covers the
  current step votes (ACT's temporal ensembling): weights exp(-decay * i), i = 0 for the oldest chunk, so a larger
  decay trusts older predictions more and decay 0 is a plain average.
- `async`: the next chunk is requested in the background when the queue (the current chunk's unexecuted actions)
  falls to `queue_threshold` (default H - replan_every: a request every replan_every steps, back to back when the
  round trip is longer). The robot keeps executing the queue meanwhile; the new chunk's row 0 belongs to the step
  of the request's observation, so when it arrives d steps later (the measured delay) it is spliced in at row d:
  no step is skipped or repeated. Consecutive chunks may disagree at the switch: the arm jumps.
- `rtc` (real-time chunking, Black et al. 2025): `async`, and each request also carries the queue's remainder,
  the predicted delay (the max of the last `delay_window` measured delays, in control steps) and the execution
  horizon, so the server guides the new chunk to continue the old one. Falls back to `async` when the policy's
  metadata does not list "rtc" in its "features" (an older server, or a model without the flow head).

Call `step(obs)` once per control step with a blocking policy (a ContextFlowClient, or a callable obs -> [H, Da];
in `rtc` mode it is called as `infer(obs, rtc={...})`), or `await astep(obs)` with an AsyncContextFlowClient (or
from any asyncio loop). `needs_observation()` says whether this step's call will send its observation, so a loop
can render images only then. The queue runs dry only when the round trip outlasts it; the step then waits, and
`waits` records how long. `trace` says where every executed action came from, `switches` every chunk change.
The first observation after `reset()` goes out with `episode_start: true` (docs/PROTOCOL.md §5.1): a server that
retargets the demo localizes its objects in that scene.
"""

from __future__ import annotations

import asyncio
import inspect
import math
import time
import warnings
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from functools import partial
from typing import Any, Callable, Deque, List, Optional, Tuple

import numpy as np

MODES = ("sync", "async", "rtc")


@dataclass
class Switch:
    """A chunk change: at `step` the executor moved to chunk number `chunk`, at its row `index`."""

    step: int
    chunk: int
    index: int  # = step - launched: the steps executed while the request was in flight (0 in sync mode)
    launched: int  # the step whose observation the request carried (the new chunk's row 0)
    delay: int  # this request's measured delay in control steps (index, plus the steps spent waiting for it)
    sent_delay: Optional[int]  # the delay d the request carried (rtc mode), None otherwise
    latency_s: float  # request to reply, wall clock


@dataclass
class _Request:
    future: Any  # concurrent.futures.Future or asyncio.Future of the chunk
    launched: int
    sent_delay: Optional[int]
    started: float


class ChunkExecutor:
    def __init__(
        self, policy: Callable[..., Any] | Any, replan_every: int = 5, ensemble_decay: float | None = None,
        mode: str = "sync", queue_threshold: int | None = None, delay_window: int = 20,
        control_hz: float | None = None, rtc_beta: float | None = None, rtc_jacobian: bool | None = None,
        history: int = 10_000,
    ) -> None:
        """policy: a callable obs -> float32 [H, Da], or an object with .infer (e.g. a ContextFlowClient).
        queue_threshold (async, rtc): request the next chunk when at most this many actions remain (default
        H - replan_every). delay_window: how many recent requests the delay estimate is the max of. control_hz: the
        loop's rate, to count the steps a robot stood waiting into a request's delay (unset: waiting adds nothing).
        rtc_beta, rtc_jacobian: override the server's guidance cap (5) and Jacobian choice (True). history: how many
        of the latest entries `trace`, `switches` and `waits` keep (a robot that never resets would grow them
        forever); `wait_count` counts every wait."""
        if replan_every < 1:
            raise ValueError(f"replan_every must be >= 1, got {replan_every}")
        if mode not in MODES:
            raise ValueError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
        if ensemble_decay is not None and mode != "sync":
            raise ValueError("ensemble_decay (temporal ensembling) needs mode='sync'")
        if queue_threshold is not None and queue_threshold < 0:
            raise ValueError(f"queue_threshold must be >= 0, got {queue_threshold}")
        if delay_window < 1:
            raise ValueError(f"delay_window must be >= 1, got {delay_window}")
        if history < 1:
            raise ValueError(f"history must be >= 1, got {history}")
        self.history = history
        self._policy = policy
        self._infer = policy.infer if hasattr(policy, "infer") else policy
        self._is_async = inspect.iscoroutinefunction(self._infer)
        self.replan_every, self.ensemble_decay, self.mode = replan_every, ensemble_decay, mode
        self.queue_threshold, self.control_hz = queue_threshold, control_hz
        self.rtc_options = {k: v for k, v in (("beta", rtc_beta), ("jacobian", rtc_jacobian)) if v is not None}
        self.delays: Deque[int] = deque(maxlen=delay_window)  # measured delays (steps): the link's, kept on reset
        self._pool: ThreadPoolExecutor | None = None
        self._warned = False
        self.reset()

    def reset(self) -> None:
        """Start a new episode: forget every chunk (a request still in flight is abandoned)."""
        self.t = 0
        self._chunks: List[Tuple[int, np.ndarray]] = []  # sync: (step the chunk starts at, [H, Da]), oldest first
        self._chunk: np.ndarray | None = None  # async, rtc: the chunk being executed, its row 0 at step _start
        self._start = 0
        self._pending: _Request | None = None
        self._polled_at: int | None = None
        self._count = 0  # chunks received this episode
        self.requests = 0  # requests sent this episode (the last may still be in flight)
        # The latest `history` entries of each, this episode:
        self.trace: Deque[Tuple[int, int, int]] = deque(maxlen=self.history)  # (step, chunk, row) of executed actions
        self.switches: Deque[Switch] = deque(maxlen=self.history)
        self.waits: Deque[Tuple[int, float]] = deque(maxlen=self.history)  # (step, seconds) stood waiting for a chunk
        self.wait_count = 0  # every wait this episode, also those `waits` no longer holds

    def close(self) -> None:
        """Stop the background thread (a request in flight finishes first)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    def __enter__(self) -> "ChunkExecutor":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # ------------------------------------------------------------ the loop's calls

    @property
    def rtc_active(self) -> bool:
        """rtc mode against a policy that supports it (metadata "features" has "rtc"; a plain callable is trusted)."""
        if self.mode != "rtc":
            return False
        meta = getattr(self._policy, "metadata", None)
        return not isinstance(meta, dict) or "rtc" in (meta.get("features") or ())

    @property
    def predicted_delay(self) -> int:
        """The delay the next request will carry: the max over the window of measured delays (0 before any)."""
        return max(self.delays) if self.delays else 0

    def _mark_start(self, obs: dict[str, Any]) -> dict[str, Any]:
        return {**obs, "episode_start": True} if self.t == 0 else obs

    def needs_observation(self) -> bool:
        """Whether the coming step() / astep() sends its observation (render images only then)."""
        if self.mode == "sync":
            return self._replan_due()
        self._poll()
        self._polled_at = self.t
        return self._pending is None and self._remaining() <= self._threshold()

    def step(self, obs: dict[str, Any]) -> np.ndarray:
        """The action [Da] for this control step (blocking policies)."""
        if self._is_async:
            raise TypeError("this policy's infer is a coroutine function: call `await executor.astep(obs)`")
        obs = self._mark_start(obs)
        if self.mode == "sync":
            if self._replan_due():
                started = time.perf_counter()
                self._add_sync_chunk(self._infer(obs), time.perf_counter() - started)
            return self._sync_action()
        self._prepare(obs, self._submit_thread)
        while self._remaining() == 0:  # nothing left to execute: the robot stands and waits
            if self._pending is None:
                self._launch(obs, self._submit_thread)
            started = time.perf_counter()
            result = self._outcome(self._pending.future.result)
            self._splice(result, time.perf_counter() - started)
        return self._emit()

    async def astep(self, obs: dict[str, Any]) -> np.ndarray:
        """step() for asyncio loops; a blocking policy then runs in a worker thread."""
        obs = self._mark_start(obs)
        if self.mode == "sync":
            if self._replan_due():
                started = time.perf_counter()
                self._add_sync_chunk(await self._submit_async(obs, {}), time.perf_counter() - started)
            return self._sync_action()
        self._prepare(obs, self._submit_async)
        while self._remaining() == 0:
            if self._pending is None:
                self._launch(obs, self._submit_async)
            started = time.perf_counter()
            try:
                result = await self._pending.future
            except BaseException:
                self._pending = None  # a failed request is dropped: the next step sends a new one
                raise
            self._splice(result, time.perf_counter() - started)
        return self._emit()

    # ------------------------------------------------------------ sync mode

    def _replan_due(self) -> bool:
        return self.t % self.replan_every == 0 or not self._chunks

    def _add_sync_chunk(self, chunk: Any, waited_s: float) -> None:
        chunk = self._check(chunk, self.replan_every)
        self.requests += 1
        self._chunks.append((self.t, chunk))
        self._count += 1
        self._waited(waited_s)
        self.switches.append(Switch(self.t, self._count, 0, self.t, 0, None, waited_s))

    def _sync_action(self) -> np.ndarray:
        # Keep the chunks that still cover this step (all but the newest only matter when ensembling).
        self._chunks = [(s, c) for s, c in self._chunks if self.t - s < len(c)]
        start, chunk = self._chunks[-1]
        if self.ensemble_decay is None:
            action = chunk[self.t - start]
        else:
            preds = np.stack([c[self.t - s] for s, c in self._chunks])  # [n, Da], oldest first
            weights = np.exp(-self.ensemble_decay * np.arange(len(preds)))
            action = (weights[:, None] * preds).sum(0) / weights.sum()
        self.trace.append((self.t, self._count, self.t - start))
        self.t += 1
        return action.astype(np.float32)

    # ------------------------------------------------------------ async and rtc modes

    def _remaining(self) -> int:
        return 0 if self._chunk is None else max(len(self._chunk) - (self.t - self._start), 0)

    def _threshold(self) -> int:
        if self.queue_threshold is not None:
            return self.queue_threshold
        return 0 if self._chunk is None else max(len(self._chunk) - self.replan_every, 0)

    def _prepare(self, obs: dict[str, Any], submit: Callable[[dict, dict], Any]) -> None:
        """Take a reply that came in, then send this step's observation if the queue is at the threshold."""
        if self._polled_at != self.t:  # needs_observation() already polled for this step: decide as it said
            self._poll()
        self._polled_at = None
        if self._pending is None and 0 < self._remaining() <= self._threshold():
            self._launch(obs, submit)

    def _poll(self) -> None:
        if self._pending is not None and self._pending.future.done():
            self._splice(self._outcome(self._pending.future.result), 0.0)

    def _outcome(self, result: Callable[[], Any]) -> Any:
        try:
            return result()
        except BaseException:
            self._pending = None  # a failed request is dropped (its error raised here): the next step sends anew
            raise

    def _launch(self, obs: dict[str, Any], submit: Callable[[dict, dict], Any]) -> None:
        kwargs: dict[str, Any] = {}
        sent = None
        n = self._remaining()
        if n and self.rtc_active:
            h = len(self._chunk)  # the remainder's rows are h - n.. of its chunk: n steps after its request
            sent = min(self.predicted_delay, n)
            kwargs["rtc"] = {"prev_actions": self._chunk[self.t - self._start:].copy(), "delay": sent,
                             "horizon": max(h - n, sent), **self.rtc_options}
        elif n and self.mode == "rtc" and not self._warned:
            self._warned = True
            warnings.warn("the server does not support real-time chunking (metadata 'features' lacks 'rtc'): "
                          "running plain async chunking", RuntimeWarning, stacklevel=3)
        self._pending = _Request(submit(obs, kwargs), self.t, sent, time.perf_counter())
        self.requests += 1

    def _splice(self, result: Any, waited_s: float) -> None:
        """The pending request's chunk replaces the queue from row (steps since it was sent) on."""
        req, self._pending = self._pending, None
        chunk = self._check(result, 1)
        index = self.t - req.launched
        delay = index + (math.ceil(waited_s * self.control_hz - 1e-9) if self.control_hz and waited_s > 0 else 0)
        self.delays.append(delay)
        if waited_s > 0:
            self._waited(waited_s)
        self._chunk, self._start = chunk, req.launched
        self._count += 1
        self.switches.append(Switch(self.t, self._count, index, req.launched, delay, req.sent_delay,
                                    time.perf_counter() - req.started))

    def _waited(self, seconds: float) -> None:
        self.waits.append((self.t, seconds))
        self.wait_count += 1

    def _emit(self) -> np.ndarray:
        row = self.t - self._start
        self.trace.append((self.t, self._count, row))
        self.t += 1
        return self._chunk[row].astype(np.float32)

    def _submit_thread(self, obs: dict[str, Any], kwargs: dict[str, Any]) -> Any:
        if self._pool is None:
            self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="contextflow-chunks")
        return self._pool.submit(self._infer, obs, **kwargs)

    def _submit_async(self, obs: dict[str, Any], kwargs: dict[str, Any]) -> Any:
        if self._is_async:
            return asyncio.ensure_future(self._infer(obs, **kwargs))
        if self._pool is None:
            self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="contextflow-chunks")
        return asyncio.get_running_loop().run_in_executor(self._pool, partial(self._infer, obs, **kwargs))

    def _check(self, chunk: Any, rows: int) -> np.ndarray:
        chunk = np.asarray(chunk, dtype=np.float32)
        if chunk.ndim != 2 or len(chunk) < rows:
            raise ValueError(f"expected a chunk [H >= {rows}, action_dim], got shape {chunk.shape}")
        return chunk
