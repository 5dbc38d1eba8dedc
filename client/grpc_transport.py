"""A gRPC Session stream (protocol/contextflow.proto) with the websocket connection's interface, for `grpc://` and
`grpcs://` URLs: the clients keep their one request loop, reconnect and demo re-send for both transports.

`send(frame)` takes the msgpack frame the clients build (client/wire.py) and sends it as a Request; `recv()` gives
the reply's map (or an error text frame, which wire.decode_reply raises as the typed error), the first being the
metadata. Failures come as the clients already know them: a refused session as wire.Refused with the HTTP status
the websocket handshake would have given (401, 503), a broken stream as wire.Dropped's ConnectionError (reconnect,
resend), a timeout as TimeoutError. Imported only for a grpc URL: it needs grpcio (contextflow-client[grpc])."""

from __future__ import annotations

import asyncio
import concurrent.futures
import threading
from typing import Any, List, Optional, Tuple, Union

import grpc

from ..protocol import contextflow_pb2_grpc as pb_grpc
from ..protocol import error_text, unpackb
from ..protocol.errors import ContextFlowError
from ..protocol.grpc_wire import ERROR_CODE_KEY, reply_message, request_proto
from .errors import FrameTooLargeError
from .wire import Refused

_OPTIONS = [("grpc.max_receive_message_length", -1), ("grpc.max_send_message_length", -1),
            ("grpc.keepalive_time_ms", 20000), ("grpc.keepalive_timeout_ms", 20000)]


class Dropped(ConnectionError):
    """The stream ended under a request (the server drained, went away, cut an idle session): reconnect."""


def target_of(url: str) -> Tuple[str, bool]:
    """'grpc://host:port' -> ('host:port', False); grpcs: TLS with the system's roots (or
    $GRPC_DEFAULT_SSL_ROOTS_FILE_PATH)."""
    scheme, _, rest = url.partition("://")
    return rest.rstrip("/"), scheme == "grpcs"


def _failure(exc: grpc.aio.AioRpcError, opening: bool) -> Exception:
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

    async def send(self, frame: bytes) -> None:
        request = request_proto(unpackb(frame, max_bytes=None))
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
    """The blocking twin for ContextFlowClient: the stream lives on one event loop thread shared by every blocking
    gRPC client of the process; send() hands the request over without waiting, recv() waits for the reply."""

    _loop: Optional[asyncio.AbstractEventLoop] = None
    _loop_lock = threading.Lock()

    def __init__(self, conn: AsyncGrpcConnection) -> None:
        self._conn = conn
        self._sent: Optional[concurrent.futures.Future] = None

    @classmethod
    def _run(cls, coro: Any) -> concurrent.futures.Future:
        with cls._loop_lock:
            if cls._loop is None:
                loop = asyncio.new_event_loop()
                threading.Thread(target=loop.run_forever, daemon=True, name="contextflow-grpc").start()
                cls._loop = loop
        return asyncio.run_coroutine_threadsafe(coro, cls._loop)

    @classmethod
    def connect(cls, url: str, api_key: Optional[str] = None, timeout: float = 10.0) -> "GrpcConnection":
        future = cls._run(AsyncGrpcConnection.connect(url, api_key, timeout))
        try:
            return cls(future.result(timeout + 1.0))
        except concurrent.futures.TimeoutError:
            future.cancel()
            raise TimeoutError(f"no metadata from {url} within {timeout:g} s") from None

    @property
    def open(self) -> bool:
        return self._conn.open

    def send(self, frame: bytes) -> None:
        self._sent = self._run(self._conn.send(frame))  # its failure surfaces in recv()

    def recv(self, timeout: Optional[float] = None) -> Union[dict, str]:
        future = self._run(self._recv())
        try:
            return future.result(timeout)
        except concurrent.futures.TimeoutError:
            future.cancel()
            raise TimeoutError("no reply before the deadline") from None

    async def _recv(self) -> Union[dict, str]:
        sent, self._sent = self._sent, None
        if sent is not None:
            await asyncio.wrap_future(sent)
        return await self._conn.recv()

    def close(self) -> None:
        try:
            self._run(self._conn.close()).result(5.0)
        except Exception:
            pass
