"""The gRPC transport (protocol/contextflow.proto) beside the websocket one, on the same event loop and core.

Thin: a Session stream is one Session of the core's registry (server/core.py); each Request becomes the map a
websocket frame would decode to (protocol/grpc_wire.py) and goes through the same `Core.serve_request` (validation, demo store, batcher,
limits, metrics with transport="grpc"), and its outcome goes back as a Reply. Refusals of a request are error
replies; where a websocket connection would be refused or closed, the stream ends with a gRPC status and the code
in the trailing metadata `contextflow-error-code` (contextflow.proto, message Error).

Limits: a message over --max-frame-bytes is refused by grpc itself (RESOURCE_EXHAUSTED); a stream's unread
requests and unsent replies are bounded by HTTP/2 flow control (a reply the peer does not take within
--ping-timeout ends the stream: not_reading); keepalive pings every --ping-interval, --ping-timeout to answer;
--idle-timeout, --max-sessions, --max-sessions-per-address, --request-timeout, the budgets (server/budget.py: a
stream over --session-rate is not read; Health and Metadata share --probe-rate, Session opens --handshake-rate)
and the drain as for websockets.

Beside ContextFlow it serves gRPC's standard services: `grpc.health.v1.Health` (Check, Watch and List; SERVING,
NOT_SERVING from the start of a drain, which keeps the port open so probes see it) and server reflection (a method's
name finds its file too: `grpcurl describe contextflow.v1.ContextFlow.Session`), so grpc_health_probe, Kubernetes'
gRPC probes and grpcurl work without our .proto. Every RPC, the standard ones included, takes its requests as raw
bytes and parses them here, so a message that is not protobuf (or holds a string that is not UTF-8) is bad_frame
(INVALID_ARGUMENT) like a broken websocket frame, never grpc's UNKNOWN with a Python exception in its details."""

from __future__ import annotations

import asyncio
import logging
from functools import partial, wraps
from typing import TYPE_CHECKING, Any, Awaitable, Callable

import grpc
from google.protobuf import descriptor_pool
from google.protobuf.message import DecodeError
from grpc_health.v1 import health, health_pb2
from grpc_reflection.v1alpha import reflection, reflection_pb2

from ..protocol import ProtocolError
from ..protocol import contextflow_pb2 as pb
from ..protocol.grpc_wire import ERROR_CODE_KEY, SERVICE, error_proto, metadata_proto, reply_proto, request_message
from .budget import RATE_LIMITED, SharedBudget, take_turn
from .http import authorized
from .sessions import Session

if TYPE_CHECKING:
    from .core import Core, Outcome

log = logging.getLogger("contextflow.server")

_UNAUTHORIZED = "unauthorized: send metadata 'authorization: Api-Key <token>' or 'Bearer <token>'"


class GrpcStream:
    """What a Session holds of its gRPC stream: the peer's address, and a way to end the stream from outside (idle
    timeout, drain) that the stream's handler takes up between requests: a read in progress is cancelled (one read
    per request, no task or wait of its own: the cheap path on every request)."""

    def __init__(self, context: grpc.aio.ServicerContext) -> None:
        self.context = context
        self.remote_address = (_peer_address(context.peer()), 0)
        self.ending: tuple[str, str] | None = None  # (code, message) once ended
        self._reader: asyncio.Task | None = None  # the handler, while it waits for the next request

    def end(self, code: str, message: str) -> None:
        if self.ending is None:
            self.ending = (code, message)
            if self._reader is not None:
                self._reader.cancel()

    async def read(self) -> Any:
        """The next request's bytes, grpc.aio.EOF when the client closed its side, None once ended."""
        if self.ending is not None:
            return None
        self._reader = asyncio.current_task()
        try:
            return await self.context.read()
        except asyncio.CancelledError:
            if self.ending is None:  # cancelled from elsewhere: not ours to swallow
                raise
            self._reader.uncancel()
            return None
        finally:
            self._reader = None


class GrpcTransport:
    def __init__(self, app: "Core") -> None:
        self.app = app
        self.streams: set[GrpcStream] = set()
        cfg = app.config
        self.server = grpc.aio.server(options=[
            ("grpc.max_receive_message_length", cfg.max_frame_bytes),
            ("grpc.max_send_message_length", -1),
            ("grpc.keepalive_time_ms", int(cfg.ping_interval_s * 1000)),
            ("grpc.keepalive_timeout_ms", int(cfg.ping_timeout_s * 1000)),
            ("grpc.keepalive_permit_without_calls", 1),
            ("grpc.http2.min_ping_interval_without_data_ms", 5000),  # clients may ping every 5 s, not faster
            ("grpc.so_reuseport", 0),  # port 0 must be a port of our own
        ])
        self.health = _BudgetedHealth(self)
        self.reflection = reflection.aio.ReflectionServicer((SERVICE, health.SERVICE_NAME, reflection.SERVICE_NAME))
        self.server.add_generic_rpc_handlers((self._handlers(), *self._standard_handlers()))

    def _handlers(self) -> grpc.GenericRpcHandler:
        """ContextFlow's RPCs with no request deserializer: each parses its bytes itself (see _parse)."""
        return grpc.method_handlers_generic_handler(SERVICE, {
            "Session": grpc.stream_stream_rpc_method_handler(
                _no_internals(self.Session), response_serializer=pb.Reply.SerializeToString),
            "Metadata": grpc.unary_unary_rpc_method_handler(
                _no_internals(self.Metadata), response_serializer=pb.ServerMetadata.SerializeToString),
            "Health": grpc.unary_unary_rpc_method_handler(
                _no_internals(self.Health), response_serializer=pb.HealthReply.SerializeToString),
        })

    def _standard_handlers(self) -> tuple[grpc.GenericRpcHandler, ...]:
        """grpc.health.v1.Health and server reflection, grpcio's own servicers behind handlers that parse the request
        bytes themselves (grpc's deserializer would end an undecodable request UNKNOWN "Unexpected <class
        'google.protobuf.message.DecodeError'>"): the registration add_HealthServicer_to_server and
        enable_server_reflection would make, but for that."""
        check, listed = health_pb2.HealthCheckRequest, health_pb2.HealthListRequest
        status = health_pb2.HealthCheckResponse.SerializeToString
        return (
            grpc.method_handlers_generic_handler(health.SERVICE_NAME, {
                "Check": grpc.unary_unary_rpc_method_handler(
                    _no_internals(self._parsed(check, self.health.Check)), response_serializer=status),
                "Watch": grpc.unary_stream_rpc_method_handler(
                    _no_internals(self._parsed(check, self.health.Watch)), response_serializer=status),
                "List": grpc.unary_unary_rpc_method_handler(
                    _no_internals(self._parsed(listed, self.health.List)),
                    response_serializer=health_pb2.HealthListResponse.SerializeToString),
            }),
            grpc.method_handlers_generic_handler(reflection.SERVICE_NAME, {
                "ServerReflectionInfo": grpc.stream_stream_rpc_method_handler(
                    self.ServerReflectionInfo,
                    response_serializer=reflection_pb2.ServerReflectionResponse.SerializeToString),
            }),
        )

    def _parsed(self, cls: Any, rpc: Callable[[Any, grpc.aio.ServicerContext], Awaitable[Any]]) -> Callable[..., Any]:
        """`rpc` (a servicer's method) on the request parsed from its bytes; undecodable: INVALID_ARGUMENT bad_frame."""

        @wraps(rpc)
        async def parsed(raw: bytes, context: grpc.aio.ServicerContext) -> Any:
            return await rpc(await self._parse_request(cls, raw, context), context)

        return parsed

    async def start(self, host: str, port: int, tls: tuple[bytes, bytes] | None) -> int:
        """Listen on host:port (0: a free port); the port."""
        address = f"[{host}]:{port}" if ":" in host else f"{host}:{port}"
        if tls is not None:
            bound = self.server.add_secure_port(address, grpc.ssl_server_credentials([(tls[1], tls[0])]))
        else:
            bound = self.server.add_insecure_port(address)
        await self.server.start()
        for service in ("", SERVICE):  # "": the server as a whole, what probes ask by default
            await self.health.set(service, health_pb2.HealthCheckResponse.SERVING)
        return bound

    async def begin_drain(self) -> None:
        """The drain begins: the port stays open so that both Health RPCs say so (NOT_SERVING, "draining"); a new
        Session gets UNAVAILABLE, open streams go on (their requests get UNAVAILABLE)."""
        await self.health.enter_graceful_shutdown()

    async def close(self, grace_s: float = 1.0) -> None:
        """The drain ends: every open stream ends with UNAVAILABLE 'server shutting down', then the port closes
        (Watch streams end with it)."""
        for stream in list(self.streams):
            stream.end("overloaded", "server shutting down")
        await self.server.stop(grace_s)

    # ------------------------------------------------------------ RPCs

    async def Health(self, request: bytes, context: grpc.aio.ServicerContext) -> pb.HealthReply:
        app = self.app
        await self._parse_request(pb.HealthRequest, request, context)
        await self._take_turn(context, app.probe_budget, "probes", "--probe-rate")
        if not app.ready or app.draining:
            return pb.HealthReply(serving=False, status="draining" if app.draining else "loading")
        if app.loaded.weights == "random":
            return pb.HealthReply(serving=True, status=f"ok: RANDOM WEIGHTS ({app.loaded.source}), not a trained policy")
        return pb.HealthReply(serving=True, status="ok")

    async def Metadata(self, request: bytes, context: grpc.aio.ServicerContext) -> pb.ServerMetadata:
        await self._parse_request(pb.MetadataRequest, request, context)
        await self._take_turn(context, self.app.probe_budget, "probes", "--probe-rate")
        await self._authorize(context)
        return self.app_metadata

    @property
    def app_metadata(self) -> pb.ServerMetadata:
        if not hasattr(self, "_metadata"):
            self._metadata = metadata_proto(self.app.meta_dict)
        return self._metadata

    async def Session(self, request_iterator: Any, context: grpc.aio.ServicerContext) -> None:
        app = self.app
        await self._take_turn(context, app.handshake_budget, "sessions opened", "--handshake-rate")
        await self._authorize(context)
        stream = GrpcStream(context)
        if not app.ready or app.draining:
            await self._abort(context, grpc.StatusCode.UNAVAILABLE, "overloaded",
                              "server is shutting down; connect to another replica" if app.draining else
                              "server is loading the model; retry shortly")
        session = Session(stream, app.store, app.default_demo, transport="grpc")
        refusal = app.admission(session)
        if refusal is not None:
            session.close()
            await self._abort(context, grpc.StatusCode.RESOURCE_EXHAUSTED, "overloaded", refusal)
        app.open_session(session)
        self.streams.add(stream)
        try:
            await context.write(pb.Reply(metadata=self.app_metadata))
            while True:
                request = await stream.read()
                if request is None:  # ended from outside (idle timeout, drain)
                    code, message = stream.ending
                    await self._abort(context, grpc.StatusCode.UNAVAILABLE, code, message, count=False)
                if request is grpc.aio.EOF:  # the client closed its side: the session ends
                    return
                if not await app.serve_request(session, _decoder(request), _Deliver(self, context)):
                    return
        finally:
            self.streams.discard(stream)
            app.close_session(session)

    async def ServerReflectionInfo(self, request_iterator: Any, context: grpc.aio.ServicerContext) -> Any:
        """grpcio-reflection's servicer, one request at a time: each parsed here (undecodable: INVALID_ARGUMENT
        bad_frame), and a `file_containing_symbol` that names a method (`contextflow.v1.ContextFlow.Session`, what
        `grpcurl describe` asks) answered with its service's file, which protobuf's pool does not find by a method's
        name. The reply's original_request is the request as sent."""
        async for raw in request_iterator:
            request = await self._parse_request(reflection_pb2.ServerReflectionRequest, raw, context)
            asked = request
            service = _service_of_method(request.file_containing_symbol) if request.HasField(
                "file_containing_symbol") else None
            if service is not None:
                asked = reflection_pb2.ServerReflectionRequest(host=request.host, file_containing_symbol=service)
            async for reply in self.reflection.ServerReflectionInfo(_one(asked), context):
                if asked is not request:
                    reply.original_request.CopyFrom(request)
                yield reply

    # ------------------------------------------------------------ helpers

    async def _parse_request(self, cls: Any, raw: bytes, context: grpc.aio.ServicerContext) -> Any:
        """A request of `cls` from its bytes, or the call ends INVALID_ARGUMENT bad_frame."""
        try:
            return _parse(cls, raw)
        except ProtocolError as err:
            await self._abort(context, grpc.StatusCode.INVALID_ARGUMENT, err.code, f"{err.code}: {err.message}")

    async def _authorize(self, context: grpc.aio.ServicerContext) -> None:
        token = self.app.config.auth_token
        if not token:
            return
        values = [v for k, v in (context.invocation_metadata() or ()) if k == "authorization"]
        if not (len(values) == 1 and authorized(values[0], token)):
            await self._abort(context, grpc.StatusCode.UNAUTHENTICATED, "unauthorized", _UNAUTHORIZED)

    async def _take_turn(self, context: grpc.aio.ServicerContext, budget: SharedBudget | None, what: str,
                         flag: str) -> None:
        """Wait for this call's turn in a server-wide budget (server/budget.py), or end it RESOURCE_EXHAUSTED. It
        does not need the model: the model's calls go first."""
        if not await take_turn(budget, partial(self.app.metrics.throttled_requests.inc, "grpc")):
            await self._abort(context, grpc.StatusCode.RESOURCE_EXHAUSTED, RATE_LIMITED,
                              f"rate_limited: too many {what} at once ({flag}); retry later")
        await self.app.worker.yield_to_model()

    async def _abort(self, context: grpc.aio.ServicerContext, status: grpc.StatusCode, code: str,
                     message: str, count: bool = True) -> None:
        """End the RPC with `status`, our `code` in the trailing metadata (counted as the websocket's refusals,
        unless the watchdog or the drain counted it already, or it is no error)."""
        if count:
            self.app.metrics.count_error(code, "grpc")
        await context.abort(status, message, trailing_metadata=((ERROR_CODE_KEY, code),))


class _Deliver:
    """Core.serve_request's `deliver` for one stream: the Reply, or the end of the stream."""

    def __init__(self, transport: GrpcTransport, context: grpc.aio.ServicerContext) -> None:
        self.transport, self.context = transport, context

    async def __call__(self, outcome: "Outcome") -> bool:
        t, context = self.transport, self.context
        if outcome.draining:  # not answered: the client reconnects (another replica) and sends it again
            await t._abort(context, grpc.StatusCode.UNAVAILABLE, "overloaded", "server shutting down")
        reply = (error_proto(outcome.error, outcome.request_id) if outcome.error is not None
                 else reply_proto(outcome.op, outcome.reply))
        timeout = t.app.config.ping_timeout_s
        try:
            async with asyncio.timeout(timeout):  # no task per reply, as wait_for would make
                await context.write(reply)
        except TimeoutError:
            await t._abort(context, grpc.StatusCode.UNAVAILABLE, "not_reading",
                           f"peer does not read: reply unread for {timeout:g} s")
        if outcome.close:  # bad_frame or rate_limited: the error reply (counted already), then the stream ends
            code = outcome.error.code
            status = grpc.StatusCode.RESOURCE_EXHAUSTED if code == RATE_LIMITED else grpc.StatusCode.INVALID_ARGUMENT
            await t._abort(context, status, code, f"{code}: {outcome.error}", count=False)
        return True


class _BudgetedHealth(health.aio.HealthServicer):
    """grpc.health.v1.Health within --probe-rate, as GET /healthz and our Health RPC are, with List, which grpcio's
    servicer (1.86) leaves to the generated base (UNIMPLEMENTED "Unexpected <class 'NotImplementedError'>"): as gRFC
    A90 specifies it, a snapshot of every registered service's status ("" included), as Check gives it; more than
    100 services fail RESOURCE_EXHAUSTED, never a truncated list."""

    MAX_LISTED = 100  # gRFC A90's limit ("" counts toward it); grpc-go's maxAllowedServices

    def __init__(self, transport: GrpcTransport) -> None:
        super().__init__()
        self.transport = transport
        self._services = {""}  # what set() was told, and "", SERVING from the start in grpcio's servicer

    async def set(self, service: str, status: Any) -> None:
        self._services.add(service)
        await super().set(service, status)

    async def List(self, request: Any, context: grpc.aio.ServicerContext) -> Any:
        await self.transport._take_turn(context, self.transport.app.probe_budget, "probes", "--probe-rate")
        if len(self._services) > self.MAX_LISTED:
            await context.abort(grpc.StatusCode.RESOURCE_EXHAUSTED,
                                f"server health list exceeds maximum capacity: {self.MAX_LISTED}")
        reply = health_pb2.HealthListResponse()
        for service in sorted(self._services):
            reply.statuses[service].CopyFrom(
                await super().Check(health_pb2.HealthCheckRequest(service=service), context))
        return reply

    async def Check(self, request: Any, context: grpc.aio.ServicerContext) -> Any:
        await self.transport._take_turn(context, self.transport.app.probe_budget, "probes", "--probe-rate")
        return await super().Check(request, context)

    async def Watch(self, request: Any, context: grpc.aio.ServicerContext) -> None:
        await self.transport._take_turn(context, self.transport.app.probe_budget, "probes", "--probe-rate")
        await super().Watch(request, context)


def _no_internals(rpc: Callable[[Any, grpc.aio.ServicerContext], Awaitable[Any]]) -> Callable[..., Awaitable[Any]]:
    """An RPC whose unexpected exception (a bug of ours) ends the call INTERNAL with our code and a plain message,
    not grpc's UNKNOWN "Unexpected <class ...>" that names our internals; the log has the traceback."""

    @wraps(rpc)
    async def guarded(request: Any, context: grpc.aio.ServicerContext) -> Any:
        try:
            return await rpc(request, context)
        except (grpc.aio.AbortError, asyncio.CancelledError):
            raise
        except Exception:
            log.exception("gRPC %s failed", rpc.__name__)
            await context.abort(grpc.StatusCode.INTERNAL, "internal server error; see the server log",
                                trailing_metadata=((ERROR_CODE_KEY, "internal"),))

    return guarded


def _parse(cls: Any, raw: bytes) -> Any:
    """The message `cls` from a request's bytes; ProtocolError (bad_frame) when they are not one."""
    try:
        return cls.FromString(raw)
    except DecodeError as exc:  # e.g. "... 'contextflow.v1.Request': String field had bad UTF-8"
        reason = str(exc).rpartition(": ")[2] or "not protobuf"
        name = cls.DESCRIPTOR.full_name
        spec = "protocol/contextflow.proto" if name.startswith("contextflow.") else cls.DESCRIPTOR.file.name
        raise ProtocolError(f"expected a serialized {name} ({spec}), got {len(raw)} bytes that do not parse as "
                            f"one: {reason}") from None


def _service_of_method(symbol: str) -> str | None:
    """'contextflow.v1.ContextFlow.Session' -> 'contextflow.v1.ContextFlow' where the symbol is a method of a service
    in the default pool (what reflection serves) that the pool does not find by itself; else None."""
    pool = descriptor_pool.Default()
    try:
        pool.FindFileContainingSymbol(symbol)
        return None
    except KeyError:
        pass
    service, _, method = symbol.rpartition(".")
    try:
        return service if method in pool.FindServiceByName(service).methods_by_name else None
    except KeyError:
        return None


async def _one(message: Any) -> Any:
    yield message


def _decoder(raw: bytes):
    async def decode() -> dict:
        return request_message(_parse(pb.Request, raw))
    return decode


def _peer_address(peer: str) -> str | None:
    """'ipv4:127.0.0.1:5000' -> '127.0.0.1', 'ipv6:[::1]:5000' -> '::1' (grpc's peer strings)."""
    kind, _, rest = peer.partition(":")
    if kind not in ("ipv4", "ipv6"):
        return peer or None
    return rest.rpartition(":")[0].strip("[]")
