"""A gRPC Session stream (protocol/contextflow.proto) with the websocket connection's interface, for `grpc://` and
`grpcs://` URLs: the clients keep their one request loop, reconnect and demo re-send for both transports.

`send(frame)` takes a Request (infer: wire.encode builds it from the validated map) or a msgpack frame the clients
build (client/wire.py: set_demo, reset) and sends it as a Request; `recv()` gives
the reply's map (or an error text frame, which wire.decode_reply raises as the typed error), the first being the
metadata. Failures come as the clients already know them: a refused session as wire.Refused with the HTTP status
the websocket handshake would have given (401, 503), a broken stream as wire.Dropped's ConnectionError (reconnect,
resend), a timeout as TimeoutError. Imported only for a grpc URL: it needs grpcio (contextflow-client[grpc])."""

from __future__ import annotations

import asyncio
import math
import queue
import threading
import time
import weakref
from typing import Any, Callable, List, NamedTuple, Optional, Tuple, Union

import grpc

from ..protocol import contextflow_pb2 as pb
from ..protocol import contextflow_pb2_grpc as pb_grpc
from ..protocol import error_text, unpackb
from ..protocol.errors import ContextFlowError
from ..protocol.grpc_wire import ERROR_CODE_KEY, SERVICE, reply_message, request_proto
from .errors import FrameTooLargeError
from .wire import Refused

# optimization_target "latency": grpc's C-core favours a reply's latency over throughput (measured: about 0.15 ms
# less per round trip, bench/grpc_bench.py)
_OPTIONS = [("grpc.max_receive_message_length", -1), ("grpc.max_send_message_length", -1),
            ("grpc.keepalive_time_ms", 20000), ("grpc.keepalive_timeout_ms", 20000),
            ("grpc.optimization_target", "latency")]


class Dropped(ConnectionError):
    """The stream ended under a request (the server drained, went away, cut an idle session): reconnect."""


def target_of(url: str) -> Tuple[str, bool]:
    """'grpc://host:port' -> ('host:port', False); grpcs: TLS with the system's roots (or
    $GRPC_DEFAULT_SSL_ROOTS_FILE_PATH)."""
    scheme, _, rest = url.partition("://")
    return rest.rstrip("/"), scheme == "grpcs"


def _failure(exc: grpc.RpcError, opening: bool) -> Exception:
    """The clients' exception for a stream that ended with a status."""
    code = dict(exc.trailing_metadata() or ()).get(ERROR_CODE_KEY)
    status, details = exc.code(), exc.details() or ""
    if status is grpc.StatusCode.UNAUTHENTICATED:
        return Refused(401, details.encode())
    if code == "overloaded" and (opening or status is grpc.StatusCode.RESOURCE_EXHAUSTED):
        return Refused(503, details.encode())  # full, or not serving yet / any more: retried with backoff
    if status is grpc.StatusCode.RESOURCE_EXHAUSTED:  # grpc's own message size limit (the client checks first)
        return FrameTooLargeError(f"the server refused the message: {details}", code="frame_too_large")
    return Dropped(f"gRPC stream ended: {status.name} {details}".strip())


def as_request(frame: Any) -> pb.Request:
    """What the clients send, as a Request: one already (infer: wire.encode), or a msgpack frame (set_demo, reset)."""
    return request_proto(unpackb(frame, max_bytes=None)) if isinstance(frame, (bytes, bytearray)) else frame


class AsyncGrpcConnection:
    """One Session stream on its own channel, used by one caller at a time (the clients' lock)."""

    def __init__(self, channel: grpc.aio.Channel, call: Any, metadata: dict) -> None:
        self._channel, self._call = channel, call
        self._pending: List[Any] = [metadata]  # the first reply, read while connecting

    @classmethod
    async def connect(cls, url: str, api_key: Optional[str] = None, timeout: float = 10.0) -> "AsyncGrpcConnection":
        target, secure = target_of(url)
        channel = (grpc.aio.secure_channel(target, grpc.ssl_channel_credentials(), options=_OPTIONS) if secure
                   else grpc.aio.insecure_channel(target, options=_OPTIONS))
        auth = (("authorization", f"Api-Key {api_key}"),) if api_key else None
        call = pb_grpc.ContextFlowStub(channel).Session(metadata=auth)
        try:
            first = await asyncio.wait_for(call.read(), timeout)
        except asyncio.TimeoutError:
            await channel.close()
            raise TimeoutError(f"no metadata from {url} within {timeout:g} s") from None
        except grpc.aio.AioRpcError as exc:
            await channel.close()
            raise _failure(exc, opening=True) from None
        except BaseException:
            await channel.close()
            raise
        if first is grpc.aio.EOF or first.WhichOneof("kind") != "metadata":
            await channel.close()
            raise Dropped(f"{url}: the stream ended before its metadata")
        return cls(channel, call, reply_message(first))

    @property
    def open(self) -> bool:
        return not self._call.done()

    async def send(self, frame: Any) -> None:
        request = as_request(frame)
        try:
            await self._call.write(request)
        except grpc.aio.AioRpcError as exc:
            raise _failure(exc, opening=False) from None
        except (asyncio.InvalidStateError, grpc.aio.UsageError) as exc:  # the RPC is over
            raise Dropped(f"gRPC stream closed: {exc}") from None

    async def recv(self) -> Union[dict, str]:
        """The next reply's map, or an error reply as the error text frame the websocket would have sent."""
        if self._pending:
            return self._pending.pop(0)
        try:
            reply = await self._call.read()
        except grpc.aio.AioRpcError as exc:
            raise _failure(exc, opening=False) from None
        if reply is grpc.aio.EOF:
            raise Dropped("the server ended the stream")
        message = reply_message(reply)
        return error_text(message) if isinstance(message, ContextFlowError) else message

    async def close(self) -> None:
        """End our side (the server's session ends normally), then the channel."""
        try:
            if not self._call.done():
                await asyncio.wait_for(self._call.done_writing(), 1.0)
                await asyncio.wait_for(self._call.code(), 1.0)  # the server's side ends too
        except Exception:
            pass
        await self._channel.close(grace=0.5)


class GrpcConnection:
    """The blocking twin for ContextFlowClient, on grpc's public sync API: a Session stream whose requests come from a
    queue the caller's thread fills (grpc's own thread takes each onto the stream) and whose replies the caller's
    thread reads off the call itself. A recv with a timeout is watched by one shared thread that cancels the stream
    when the deadline passes (a blocking read of a grpc stream has none)."""

    def __init__(self, channel: grpc.Channel, stream: "_Stream") -> None:
        self._channel, self._stream = channel, stream
        self._call = stream.call  # iterating it gives the Replies; an ended stream raises it as grpc.RpcError
        self._pending: List[Any] = []
        self.deadline: Optional[float] = None  # monotonic time a recv in progress gives up at (_Deadlines)
        self.timed_out = False

    @classmethod
    def connect(cls, url: str, api_key: Optional[str] = None, timeout: float = 10.0) -> "GrpcConnection":
        target, secure = target_of(url)
        channel = (grpc.secure_channel(target, grpc.ssl_channel_credentials(), options=_OPTIONS) if secure
                   else grpc.insecure_channel(target, options=_OPTIONS))
        auth = (("authorization", f"Api-Key {api_key}"),) if api_key else None
        conn = cls(channel, _open_stream(channel, auth))
        try:
            first = conn._next(timeout)
        except grpc.RpcError as exc:
            conn.close()
            raise _failure(exc, opening=True) from None
        except TimeoutError:
            conn.close()
            raise TimeoutError(f"no metadata from {url} within {timeout:g} s") from None
        except BaseException:
            conn.close()
            raise
        if first is None or first.WhichOneof("kind") != "metadata":
            conn.close()
            raise Dropped(f"{url}: the stream ended before its metadata")
        conn._pending.append(reply_message(first))
        return conn

    @property
    def open(self) -> bool:
        return not self._call.done()

    def send(self, frame: Any) -> None:
        """Put the Request on the stream; a failure of the stream surfaces in recv()."""
        if self._call.done():
            raise Dropped("gRPC stream closed")
        self._stream.write(as_request(frame))

    def recv(self, timeout: Optional[float] = None) -> Union[dict, str]:
        """The next reply's map, or an error reply as the error text frame the websocket would have sent."""
        if self._pending:
            return self._pending.pop(0)
        try:
            reply = self._next(timeout)
        except grpc.RpcError as exc:
            raise _failure(exc, opening=False) from None
        if reply is None:
            raise Dropped("the server ended the stream")
        message = reply_message(reply)
        return error_text(message) if isinstance(message, ContextFlowError) else message

    def _next(self, timeout: Optional[float]) -> Any:
        """The stream's next Reply (None at its end) on this thread; TimeoutError after `timeout` seconds."""
        if timeout is not None:
            _Deadlines.watch(self, time.monotonic() + timeout)
        try:
            return next(self._call, None)
        except grpc.RpcError:
            if self.timed_out:
                raise TimeoutError("no reply before the deadline") from None
            raise
        finally:
            self.deadline = None

    def close(self) -> None:
        """End our side (the server's session ends normally), wait briefly for the server's, close the channel."""
        try:
            if self._stream.half_close():
                while self._next(1.0) is not None:  # replies nobody asked for, then the server's end
                    pass
        except Exception:
            pass
        self._channel.close()


class _Stream(NamedTuple):
    """A Session stream as GrpcConnection drives it."""

    call: Any  # iterating it gives the Replies; it is a grpc.Call (done, cancel)
    write: Callable[[Any], Any]  # write(request): onto the stream
    half_close: Callable[[], bool]  # False when the stream is over already


def _open_stream(channel: grpc.Channel, metadata: Any) -> _Stream:
    """The Session through `grpc.Channel.stream_stream` with a request iterator: grpc's own thread takes each request
    from a queue onto the stream, the caller's thread iterates the replies (grpcio's public API only)."""
    requests: "queue.SimpleQueue[Any]" = queue.SimpleQueue()
    session = channel.stream_stream(_METHOD, request_serializer=pb.Request.SerializeToString,
                                    response_deserializer=pb.Reply.FromString)
    call = session(iter(requests.get, _END), metadata=metadata)

    def half_close() -> bool:
        requests.put(_END)
        return not call.done()

    return _Stream(call, requests.put, half_close)


_END = object()  # the end of a stream's requests: the client half-closes
_METHOD = f"/{SERVICE}/Session"


class _Deadlines:
    """One thread for every GrpcConnection: cancels the stream of a recv whose deadline passed. It sleeps until the
    earliest deadline it knows of and is woken only for an earlier one, so a robot's loop (a request every few
    tens of ms, each with the same timeout) wakes it about once per timeout, not per request."""

    _cond = threading.Condition()
    _conns: "weakref.WeakSet[GrpcConnection]" = weakref.WeakSet()
    _wake_at = math.inf  # when the thread looks next
    _thread: Optional[threading.Thread] = None

    @classmethod
    def watch(cls, conn: GrpcConnection, deadline: float) -> None:
        with cls._cond:  # uncontended but for the thread's look: a deadline is never missed
            conn.deadline = deadline
            cls._conns.add(conn)
            if deadline < cls._wake_at:
                cls._wake_at = deadline
                if cls._thread is None:
                    cls._thread = threading.Thread(target=cls._run, daemon=True, name="contextflow-grpc-deadlines")
                    cls._thread.start()
                cls._cond.notify()

    @classmethod
    def _run(cls) -> None:
        with cls._cond:
            while True:
                now, late, cls._wake_at = time.monotonic(), [], math.inf
                for conn in list(cls._conns):
                    deadline = conn.deadline  # None: no recv in progress (cleared without the lock)
                    if deadline is not None and now >= deadline:
                        late.append(conn)
                    elif deadline is not None:
                        cls._wake_at = min(cls._wake_at, deadline)
                for conn in late:
                    conn.timed_out = True
                    conn._call.cancel()
                cls._cond.wait(None if cls._wake_at == math.inf else cls._wake_at - now)
