"""What ContextFlowClient and AsyncContextFlowClient share: their state and every decision they take, written once.
No I/O here, no torch.

Each operation (connect, set_demo, infer, reset, close) is a generator that yields the I/O it needs, one step at a
time, as a call of the client's own primitives (`_io_connect()`, `_io_send(conn, frame)`, `_io_recv(conn,
timeout)` -> the message, `_io_close(conn)`, `_io_sleep(seconds)`, `_io_compute(fn, *args)` -> fn(*args), for CPU
work the async client moves off its event loop), and receives the step's result or exception back. The sync client
runs a step by calling it, the async client by awaiting it (`run` and its twin in async_client.py), so opening a
session, restoring the demo on a new one, reconnecting with backoff and re-sending an evicted demo are one code
for both. Failures come as the transports raise them: websockets' InvalidStatus and ConnectionClosed, wire.Refused,
OSError, and TimeoutError (the async client turns asyncio's into the builtin, which it is only from Python 3.11)."""

from __future__ import annotations

from functools import partial
from typing import Any, Callable, Generator

from websockets.exceptions import ConnectionClosed, InvalidStatus

from ..protocol import Episode, Metadata
from . import wire
from .errors import ConnectionLostError, DemoEvictedError, ReceiveTimeoutError, ServerError

Steps = Generator[Callable[[], Any], Any, Any]  # yields steps, is sent their results, returns the operation's


class ClientCore:
    """One client's state and decisions. `url`: ws://, wss://, grpc:// or grpcs://; `api_key`: the server's
    --auth-token; `timeout`: seconds a reply may take (else ReceiveTimeoutError); `connect_timeout`: seconds to
    connect and get the metadata; `backoff`: the reconnect delays."""

    def __init__(
        self, url: str, api_key: str | None = None, timeout: float = 30.0, connect_timeout: float = 10.0,
        backoff: wire.Backoff | None = None,
    ) -> None:
        self.url, self.api_key, self.timeout, self.connect_timeout = url, api_key, timeout, connect_timeout
        self.backoff = backoff or wire.Backoff()
        self._ws: Any = None  # the open connection: a websocket, or a gRPC stream for grpc:// URLs
        self._episode: Episode | dict | None = None  # kept to re-prepare the demo if a new server differs
        self._demo: bytes | None = None  # the prepared set_demo frame, re-sent after reconnects
        # this episode's retargeting estimate (a reply's `retarget`), sent back with its later observations so a new
        # session (a reconnect, another replica) continues the episode with it (docs/PROTOCOL.md §5.1.2)
        self._estimate: dict[str, Any] | None = None
        self._localizes = True  # the server localizes on the next observation (the first with this demo)
        self.metadata: dict[str, Any] = {}
        self.meta: Metadata | None = None
        self.last_reply: dict[str, Any] = {}
        self._start()

    def _start(self) -> None:
        """The client's own set-up, last in __init__: its lock (the sync client connects here too)."""
        raise NotImplementedError

    @property
    def server_timing(self) -> dict[str, float]:
        return self.last_reply.get("server_timing", {})

    def _is_open(self, conn: Any) -> bool:
        raise NotImplementedError

    # ------------------------------------------------------------ operations

    def _set_demo(self, episode: Episode | dict) -> Steps:
        yield from self._ensure_connected()
        frame = yield partial(self._io_compute, wire.demo_frame, episode, self.meta)  # resizing: off the loop
        wire.check_size(frame, self.meta)
        reply = yield from self._request(frame)
        self._episode, self._demo, self._estimate, self._localizes = episode, frame, None, True
        return reply

    def _infer(self, obs: dict[str, Any], seed: int | None, rtc: dict[str, Any] | None) -> Steps:
        yield from self._ensure_connected()
        if obs.get("episode_start"):
            self._estimate = None  # a new episode: the server localizes anew
        elif self._estimate is not None and "retarget" not in obs:
            obs = {**obs, "retarget": self._estimate}
        localizes = self._localizes or bool(obs.get("episode_start"))
        message = wire.infer_message(obs, self.meta, seed, rtc, localize=localizes)
        frame = wire.encode(message, self.url)
        wire.check_size(frame, self.meta)
        try:
            reply = yield from self._request(frame)
        except DemoEvictedError:
            if self._demo is None:
                raise
            yield from self._request(self._demo)
            reply = yield from self._request(frame)
        self.last_reply, self._localizes = reply, False
        found = reply.get("retarget")
        if isinstance(found, dict) and not found.get("carried"):
            self._estimate = {k: found[k] for k in ("object_m", "destination_m", "object_yaw_rad", "status", "action")
                              if k in found}
        return wire.actions_of(reply)

    def _reset(self) -> Steps:
        self._episode = self._demo = self._estimate = None
        self._localizes = True
        yield from self._ensure_connected()
        yield from self._request(wire.RESET_FRAME)

    # ------------------------------------------------------------ connection

    def _request(self, frame: bytes) -> Steps:
        """Send one frame and read its reply, reconnecting (and re-sending the demo) if the link drops."""
        for attempt in range(self.backoff.attempts + 1):
            yield from self._ensure_connected()
            try:
                yield partial(self._io_send, self._ws, frame)
                reply = yield partial(self._io_recv, self._ws, self.timeout)
            except TimeoutError:
                yield from self._drop()
                raise ReceiveTimeoutError(f"no reply from {self.url} within {self.timeout:g} s") from None
            except (ConnectionClosed, OSError) as exc:
                final = wire.final_close(*close_info(exc))
                yield from self._drop()
                if final is not None:
                    raise final from None
                yield partial(self._io_sleep, self.backoff.delay(attempt))
                continue
            try:
                return wire.decode_reply(reply)
            except ServerError as err:
                if err.code in wire.CLOSING_CODES:  # the server closes after these: start afresh next time
                    yield from self._drop()
                raise
        raise ConnectionLostError(f"lost the connection to {self.url} and could not restore it")

    def _ensure_connected(self) -> Steps:
        if self._ws is not None and self._is_open(self._ws):
            return
        yield from self._drop()
        last: Exception | None = None
        for attempt in range(self.backoff.attempts + 1):
            if attempt:
                yield partial(self._io_sleep, self.backoff.delay(attempt - 1))
            try:
                yield from self._open()
                return
            except (InvalidStatus, wire.Refused) as exc:
                status, body = wire.refusal(exc)
                last = wire.handshake_error(status, body)
                if status != 503:  # only "full"/"shutting down" may pass
                    raise last from None
            except (ConnectionClosed, OSError, TimeoutError) as exc:
                last = wire.overloaded_close(*close_info(exc)) or exc
        if isinstance(last, ServerError):
            raise last
        raise ConnectionLostError(f"cannot connect to {self.url}: {last}") from last

    def _open(self) -> Steps:
        ws = yield self._io_connect
        try:
            raw, meta = wire.parse_metadata((yield partial(self._io_recv, ws, self.connect_timeout)))
            if self.meta is not None and self._episode is not None and meta != self.meta:
                self._demo = wire.demo_frame(self._episode, meta)  # another model behind the URL now
                self._estimate = None  # whose retargeting may differ
            if self._demo is not None:  # a new session knows nothing: restore the demo first
                yield partial(self._io_send, ws, self._demo)
                wire.decode_reply((yield partial(self._io_recv, ws, self.timeout)))
        except BaseException:
            yield partial(self._io_close, ws)
            raise
        self._ws, self.metadata, self.meta = ws, raw, meta

    def _drop(self) -> Steps:
        if self._ws is not None:
            ws, self._ws = self._ws, None
            try:
                yield partial(self._io_close, ws)
            except Exception:
                pass


class Operation:
    """One operation, driven step by step: `.step` is what to run next until `.done`, then `.result` is what it
    returned."""

    def __init__(self, steps: Steps) -> None:
        self.steps, self.done, self.result = steps, False, None
        self.resume(None, None)

    def resume(self, result: Any, error: BaseException | None) -> None:
        """Hand the operation its last step's result, or the exception the step raised (every one, a
        KeyboardInterrupt or a cancellation too: the operation decides); what the operation raises comes out here."""
        try:
            self.step = self.steps.send(result) if error is None else self.steps.throw(error)
        except StopIteration as stop:
            self.done, self.result = True, stop.value


def run(steps: Steps) -> Any:
    """What an operation returns (or raises), its steps plain calls (the sync client's)."""
    op = Operation(steps)
    while not op.done:
        op.resume(*_called(op.step))
    return op.result


def _called(step: Callable[[], Any]) -> tuple[Any, BaseException | None]:
    try:
        return step(), None
    except BaseException as exc:
        return None, exc


def close_info(exc: Exception) -> tuple[int | None, str | None]:
    """The close code and reason a websocket ConnectionClosed carries, else (None, None)."""
    if isinstance(exc, ConnectionClosed) and exc.rcvd is not None:
        return exc.rcvd.code, exc.rcvd.reason
    return None, None
