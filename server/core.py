"""The transport-neutral core of the server: sessions, the one request path (decode -> validate -> demo store ->
batcher -> reply), limits, budgets and metrics. The transports (server/ws_app.py, server/grpc_app.py) turn their
messages into the request maps a websocket frame decodes to and hand them to `Core.serve_request`; neither is
imported here.

Refusals are values: a ValidationError becomes an error Outcome and the session goes on; a ProtocolError (the
message itself is broken) is an error Outcome with `close`, as is a session that stays over its request budget
(`rate_limited`, server/budget.py). Each transport says what those are on its wire."""

from __future__ import annotations

import asyncio
import logging
import time
from dataclasses import dataclass
from typing import Any, Awaitable, Callable, ClassVar

import numpy as np

from ..protocol import (
    FEATURE_RETARGET,
    FEATURE_RTC,
    OP_KEY,
    OPS,
    PLAIN_OP,
    REQUEST_ID_KEY,
    ContextFlowError,
    DemoSpec,
    Episode,
    Infer,
    Metadata,
    ProtocolError,
    Reset,
    SetDemo,
    ValidationError,
    parse_episode,
    parse_request,
    request_id_of,
)
from ..protocol.messages import Request
from .batcher import Batcher, ModelWorker
from .budget import RATE_LIMITED, SessionBudget, SharedBudget
from .config import ServerConfig
from .demo_pool import DemoPool
from .demo_store import DemoStore
from .guard import check_demo, check_observation, encoding_is_finite
from .limits import protocol_limits, published_limits
from .loading import LoadedPolicy
from .metrics import Metrics
from .retargeting import demo_view, session_cache, uncalibrated
from .sessions import Demo, Session, SessionRegistry

log = logging.getLogger("contextflow.server")

_MODEL_OPS = ("infer", "set_demo")  # what a session that uses the model sends (and is answered)


@dataclass
class Outcome:
    """What became of one request: a reply map, or an error (`close`: a protocol violation, the session ends after
    the error), or nothing (`draining`: not answered, the session ends)."""

    op: str  # a name of protocol.OPS, or unknown
    reply: dict[str, Any] | None = None
    error: ContextFlowError | None = None
    close: bool = False
    draining: bool = False
    request_id: str | None = None  # the request's "request_id", echoed in its reply or error


@dataclass
class _Stored:
    cache: Any  # model DemoCache
    prompt: str
    view: Any = None  # model DemoView when the server retargets and the demo came calibrated (retargeting.py)


def _layout_map(layout: Any) -> dict | None:
    """A RobotLayout as the metadata's map (lists, as it reads back from the wire); None: none declared."""
    if layout is None:
        return None
    return {k: list(v) if isinstance(v, tuple) else v for k, v in layout.to_dict().items()}


def metadata_for(loaded: LoadedPolicy, config: ServerConfig) -> Metadata:
    """The metadata frame: the pinned keys, plus what was loaded ("weights": trained | random, "precision"), what
    the checkpoint's state and actions mean ("semantics", from its training record; {} when unknown), its robot
    layout ("robot": robots/layout.py's fields, None when it declares none) and the optional request features the
    model supports ("features": "rtc" for real-time chunking, flow head only)."""
    c = loaded.policy.config
    features = [FEATURE_RTC] if getattr(loaded.policy, "supports_rtc", False) else []
    sampling = loaded.policy.sampling
    if sampling.retarget != "off":
        features.append(FEATURE_RETARGET)
    return Metadata(
        preset=c.preset, cameras=tuple(c.cameras), image_size=tuple(c.image_size), state_dim=c.state_dim,
        action_dim=c.action_dim, action_horizon=c.action_horizon, flow_steps=sampling.flow_steps,
        demo_spec=DemoSpec(c.demo_frames, c.demo_states, c.demo_actions), limits=protocol_limits(config),
        extra={"attention": getattr(c, "attention", None), "weights": loaded.weights,
               "precision": loaded.precision, "semantics": loaded.semantics, "features": features,
               "sampling": sampling.to_dict(), "robot": _layout_map(c.robot)},
    )


class Core:
    def __init__(self, loaded: LoadedPolicy, config: ServerConfig, default_demo: Episode | None = None) -> None:
        self.loaded, self.policy, self.config = loaded, loaded.policy, config
        self.meta = metadata_for(loaded, config)
        frame = self.meta.to_dict()
        frame["limits"] = published_limits(config)
        self.meta_dict = frame  # the metadata frame's map (each transport sends it in its own form)
        self.metrics = Metrics()
        self.store = DemoStore(config.cache_bytes)
        self.pool = DemoPool(config.cache_bytes)
        self.sessions = SessionRegistry(config.max_sessions)
        # server-wide budgets for what has no session to charge (server/budget.py); None: unlimited
        self.probe_budget = _shared(config.probe_rate, config.probe_rate, config.budget_max_wait_s)
        self.handshake_budget = _shared(config.handshake_rate, config.max_sessions, config.budget_max_wait_s)
        self.worker = ModelWorker(loaded.compute)
        self.batcher = Batcher(
            self.policy, self.worker, self.metrics, window_ms=config.batch_window_ms, max_batch=config.max_batch,
            could_join=self.sessions.with_demo, inline_max_ms=config.inline_max_ms,
        )
        self._default_episode = default_demo
        self.default_demo: Demo | None = None
        self._encoding: dict[str, asyncio.Event] = {}  # demos being encoded now: a second sender waits
        self.in_flight = 0
        self.ready = False
        self.draining = False


    # ------------------------------------------------------------ lifecycle

    async def start(self) -> None:
        self.batcher.start()
        if self.config.warmup:
            await self.worker.run(self._warmup)
        if self._default_episode is not None:
            episode = parse_episode(self._default_episode.to_wire(), self.meta, field="default_demo")
            check_demo(episode, self.policy.norm_stats, self.config.max_normalized_abs, field="default_demo")
            self.default_demo, _, _ = await self._store_demo(episode, pinned=True)
        self.ready = True

    def _warmup(self) -> None:
        m, spec = self.meta, self.meta.demo_spec
        h, w = m.image_size
        demo = {"images": {c: np.zeros((spec.frames, h, w, 3), np.uint8) for c in m.cameras},
                "state": np.zeros((spec.states, m.state_dim), np.float32),
                "actions": np.zeros((spec.actions, m.action_dim), np.float32), "prompt": ""}
        obs = {"images": {c: np.zeros((h, w, 3), np.uint8) for c in m.cameras},
               "state": np.zeros(m.state_dim, np.float32), "prompt": ""}
        cache = self.policy.encode_demo(demo)
        self.policy.sample_actions([obs], [cache], noise=self.policy.make_noise([0]))
        if FEATURE_RTC in self.meta.extra["features"]:  # the guided sampler's first call is slower: make it here
            rtc = {"prev_actions": np.zeros((m.action_horizon, m.action_dim), np.float32), "delay": 1, "horizon": 1}
            self.policy.sample_actions([obs], [cache], noise=self.policy.make_noise([0]), rtc=[rtc])


    def count_cut(self, why: str, transport: str = "websocket") -> None:
        """Count a session cut outside a request (idle, not reading, refused at the door) as an error."""
        self.metrics.count_error(why, transport)

    # ------------------------------------------------------------ sessions (both transports)

    def admission(self, session: Session) -> str | None:
        """Why this new session cannot open now (full, crowded address, draining), or None."""
        per_address = self.config.max_sessions_per_address
        if per_address and self.sessions.from_address(session.address) >= per_address:
            return f"too many sessions from {session.address}: {per_address} (--max-sessions-per-address)"
        if self.sessions.full or self.draining:
            return f"server full: {self.sessions.max_sessions} sessions (--max-sessions)"
        return None

    def open_session(self, session: Session) -> None:
        cfg = self.config
        if cfg.session_rate:
            session.budget = SessionBudget(cfg.session_rate, cfg.session_burst, cfg.rate_close_after_s)
        self.sessions.add(session)
        self._count_sessions(session.transport)

    def close_session(self, session: Session) -> None:
        self.sessions.remove(session)
        self._count_sessions(session.transport)

    def _count_sessions(self, transport: str) -> None:
        self.metrics.sessions.set(len(self.sessions))
        self.metrics.transport_sessions.set(self.sessions.count(transport), transport)

    async def serve_request(self, session: Session, decode: Callable[[], Awaitable[Any]],
                            deliver: Callable[[Outcome], Awaitable[bool]]) -> bool:
        """Answer one request of a session, whatever its transport: `decode()` gives the request's map (a frame's,
        or a gRPC Request's), `deliver(outcome)` sends the reply or error and says whether the session goes on.
        The request counts as in flight (the drain waits for it) until its reply is delivered."""
        if not await self._within_budget(session, deliver):
            return False
        if session.uses_model:
            return await self._serve(session, decode, deliver)
        async with self.worker.between_calls():  # its last request did not reach the model: the model goes first
            return await self._serve(session, decode, deliver)

    async def _serve(self, session: Session, decode: Callable[[], Awaitable[Any]],
                     deliver: Callable[[Outcome], Awaitable[bool]]) -> bool:
        started = time.perf_counter()
        self.in_flight += 1
        session.busy += 1
        outcome = Outcome("unknown")
        try:
            outcome = await self._outcome(session, decode, started)
            session.uses_model = outcome.error is None and outcome.op in _MODEL_OPS
            if outcome.error is not None:
                self.metrics.count_error(outcome.error.code, session.transport)
            return await deliver(outcome)
        finally:
            self.in_flight -= 1
            session.busy -= 1
            session.last_frame = time.monotonic()
            self.metrics.observe_latency(time.perf_counter() - started, outcome.op, session.transport)

    async def _within_budget(self, session: Session, deliver: Callable[[Outcome], Awaitable[bool]]) -> bool:
        """Hold the session's request back until its budget has a token for it; meanwhile its transport reads
        nothing more from the peer (back-pressure). False once it closed a session that stayed over its budget."""
        budget = session.budget
        wait = budget.wait_s() if budget is not None else 0.0
        if not wait:
            return True
        transport = session.transport
        self.metrics.throttled_requests.inc(transport)
        if budget.throttled == 1:
            self.metrics.throttled_sessions.inc(transport)
        if budget.sustained():
            cfg = self.config
            self.metrics.rate_closed_sessions.inc(transport)
            self.metrics.count_error(RATE_LIMITED, transport)
            err = ValidationError(f"over {cfg.session_rate:g} requests/s (--session-rate) for "
                                  f"{cfg.rate_close_after_s:g} s (--rate-close-after)", code=RATE_LIMITED)
            await deliver(Outcome("unknown", error=err, close=True))
            return False
        await asyncio.sleep(wait)
        return True

    async def _outcome(self, session: Session, decode: Callable[[], Awaitable[Any]], started: float) -> Outcome:
        outcome = Outcome("unknown")
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.config.request_timeout_s
        try:
            async with asyncio.timeout_at(deadline):  # decoding included; no extra task
                message = await decode()
                outcome.op = _op_name(message)
                self.metrics.count_request(outcome.op, session.transport)
                if self.draining:
                    outcome.draining = True
                    return outcome
                outcome.request_id = request_id_of(message)
                reply = await self._answer(session, message, outcome.op, started)
            if loop.time() > deadline:  # an inline model call (server/batcher.py) held the loop past the deadline:
                raise TimeoutError      # no await was left for the timer to fire at
            if "server_timing" in reply:  # frame received -> reply ready, as openpi's servers report it (the
                # stages: parse_ms decode + validation, queue_ms -> model call, infer_ms the call; docs/SERVING.md)
                reply["server_timing"]["total_ms"] = (time.perf_counter() - started) * 1e3
            if outcome.request_id is not None:
                reply[REQUEST_ID_KEY] = outcome.request_id
            outcome.reply = reply
        except ProtocolError as err:
            outcome.error, outcome.close = err, True
        except ContextFlowError as err:
            outcome.error = err
        except TimeoutError:
            outcome.error = ValidationError(f"no answer within {self.config.request_timeout_s:g} s", code="timeout")
        except Exception:  # a bug of ours: answer, log, keep the session and the server alive
            log.exception("session %d: %s failed", session.id, outcome.op)
            outcome.error = ContextFlowError("internal server error; see the server log", code="internal")
        return outcome

    # ------------------------------------------------------------ requests

    async def _answer(self, session: Session, message: Any, op: str, received: float) -> dict[str, Any]:
        if op in OPS and OPS[op].heavy:  # e.g. validating, subsampling, resizing, hashing a multi-MB demo
            request = await asyncio.to_thread(_parse_off_loop, message, self.meta)
        else:  # an observation is small (the client resized it): parsing it here beats a thread handoff
            request = parse_request(message, self.meta)
        return await self.HANDLERS[type(request)](self, session, request, message, received)

    async def _set_demo(self, session: Session, request: SetDemo, message: dict, received: float) -> dict[str, Any]:
        check_demo(request.episode, self.policy.norm_stats, self.config.max_normalized_abs)
        unmoved = uncalibrated(self.policy, request.episode)  # raises where sampling.json says retarget_required
        demo, cached, encode_ms = await self._store_demo(request.episode)
        session.use(demo)
        reply = {"ok": True, "demo_id": demo.key, "cached": cached, "encode_ms": encode_ms}
        if unmoved is not None:  # a retargeting checkpoint that will replay this demo where it was: said, not silent
            reply["warnings"] = [unmoved]
            self.metrics.uncalibrated_demos.inc()
            log.warning("set_demo: %s", unmoved)
        return reply

    async def _reset(self, session: Session, request: Reset, message: dict, received: float) -> dict[str, Any]:
        session.reset()
        return {"ok": True}

    async def _infer_request(self, session: Session, request: Infer, message: dict,
                             received: float) -> dict[str, Any]:
        stats, bound = self.policy.norm_stats, self.config.max_normalized_abs
        check_observation(request.observation, stats, bound, message)
        parse_ms = (time.perf_counter() - received) * 1e3
        if OP_KEY not in message and "demo" in message:
            # An openpi client cannot send set_demo: it may carry the demo in every observation instead.
            # Identical demos hash to the cached entry, so only the first one is encoded.
            carried = await asyncio.to_thread(_parse_off_loop, {OP_KEY: "set_demo", "demo": message["demo"]},
                                              self.meta)
            check_demo(carried.episode, stats, bound)
            demo, _, _ = await self._store_demo(carried.episode)
            session.use(demo)
        reply = await self._infer(session, request)
        reply["server_timing"]["parse_ms"] = parse_ms
        return reply

    # What each op does: its request class (protocol.OPS) -> its handler (tests/test_protocol_ops.py checks all are)
    HANDLERS: ClassVar[dict[type, Callable[..., Awaitable[dict[str, Any]]]]] = {
        SetDemo: _set_demo, Infer: _infer_request, Reset: _reset,
    }

    async def _infer(self, session: Session, request: Infer) -> dict[str, Any]:
        obs = request.observation
        if obs.demo_id is not None and (session.demo is None or session.demo.key != obs.demo_id):
            stored = self.store.get(obs.demo_id)
            if stored is None and self.store.was_evicted(obs.demo_id):
                raise ValidationError(
                    f"demo {obs.demo_id[:16]}... was evicted from the server's cache (--cache-bytes); send set_demo "
                    "again", "demo_id", code="demo_evicted",
                )
            if stored is None:
                raise ValidationError(
                    f"demo {obs.demo_id[:16]}... is not held by this server (never sent, or evicted long ago); send "
                    "set_demo", "demo_id", code="no_demo",
                )
            session.use(Demo(obs.demo_id, stored.prompt))
        stored = self.store.get(session.demo.key) if session.demo is not None else None
        if stored is None and session.demo is not None:  # evictions detach sessions; belt and braces
            session.mark_evicted()
        if stored is None:
            if session.evicted:
                raise ValidationError(
                    "this session's demo was evicted from the server's cache (--cache-bytes); send set_demo again",
                    "demo", code="demo_evicted",
                )
            raise ValidationError(
                "no demo for this session: send {'op': 'set_demo', 'demo': episode} first "
                "(or start the server with --default-demo)", "demo", code="no_demo",
            )
        rtc = obs.rtc.to_model() if obs.rtc is not None else None
        cache, moved = await session_cache(self.policy, session, stored.cache, stored.view, obs, self.metrics, log)
        actions, timing = await self.batcher.infer(obs.to_model(stored.prompt), cache, obs.seed, rtc)
        reply = {"actions": actions, "server_timing": timing}
        if moved is not None:
            reply["retarget"] = moved
        return reply

    async def _store_demo(self, episode: Episode, pinned: bool = False) -> tuple[Demo, bool, float]:
        """Encode a demo once per content hash; (demo, whether it was already cached, encode ms)."""
        key = episode.content_hash()
        while key in self._encoding:  # the same demo is being encoded for another session: share it
            await self._encoding[key].wait()
        stored = self.store.get(key)
        if stored is not None:
            self.metrics.cache_hits.inc()
            return Demo(key, stored.prompt), True, 0.0
        done = self._encoding[key] = asyncio.Event()
        try:
            started = time.perf_counter()
            cache, finite = await self.worker.run(self._encode, episode.to_wire())
            encode_s = time.perf_counter() - started
            self.metrics.model_latency.observe(encode_s, "encode_demo")
            if not finite:  # every infer on it would fail: refused here, once
                raise ValidationError("expected a demo whose encoding is finite; this one's is not (NaN or inf in "
                                      "its encoded tokens or KV)", "demo")
            nbytes = self.pool.entry_bytes(cache)
            if not self.store.fits(nbytes):
                raise ValidationError(
                    f"the encoded demo needs {nbytes} bytes but the cache budget is {self.store.budget_bytes} "
                    "(--cache-bytes)", "demo", code="overloaded",
                )
            evicted = self.store.put(key, _Stored(cache, episode.prompt, demo_view(self.policy, episode)), nbytes,
                                     pinned=pinned)
            self._detach(evicted)
            self.metrics.cache_bytes.set(self.store.nbytes)
            self.metrics.cache_pool_bytes.set(self.pool.allocated_bytes)
            self.metrics.cache_entries.set(len(self.store))
            return Demo(key, episode.prompt), False, encode_s * 1e3
        finally:
            del self._encoding[key]
            done.set()

    def _encode(self, demo: dict) -> tuple[Any, bool]:
        """On the model worker: the DemoCache (in a pool slot) and whether it is finite."""
        cache = self.policy.encode_demo(demo)
        finite = encoding_is_finite(cache)
        return (self.pool.adopt(cache) if finite else cache), finite

    def _detach(self, evicted: list[str]) -> None:
        if not evicted:
            return
        self.metrics.evictions.inc(by=len(evicted))
        gone = set(evicted)
        for s in self.sessions.sessions.values():
            if s.demo is not None and s.demo.key in gone:
                s.mark_evicted()


def _parse_off_loop(message: dict, meta: Metadata) -> Request:
    request = parse_request(message, meta)
    if isinstance(request, SetDemo):
        request.episode.content_hash()  # computed here, in the thread, and remembered by the Episode
    return request


def _shared(rate: float, burst: float, max_wait_s: float) -> SharedBudget | None:
    return SharedBudget(rate, max(1.0, burst), max_wait_s) if rate else None


def _op_name(message: Any) -> str:
    if not isinstance(message, dict):
        return "unknown"
    op = message.get(OP_KEY, PLAIN_OP)  # a nil "op" parses as infer but is counted as unknown
    return op if isinstance(op, str) and op in OPS else "unknown"
