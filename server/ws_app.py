"""The websocket transport: one connection is one session; msgpack frames in, reply frames or error text frames
out (docs/PROTOCOL.md §1-§9), through the core's one request path (server/core.py). /healthz, /metrics, the token
and admission are answered during the handshake (server/http.py).

A ProtocolError's or rate_limited's error frame is followed by a close (1008) with the reason; a request that
arrives during a drain is not answered (close 1001)."""

from __future__ import annotations

import asyncio
from functools import partial
from typing import Any

from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.exceptions import ConnectionClosed

from ..protocol import error_text, packb, unpackb
from ..protocol.codec import FrameBudgetError
from ..protocol.errors import ProtocolError
from .core import Core, Outcome
from .http import make_process_request
from .sessions import Session
from .watchdog import connection_class

_CLOSE_REASON_BYTES = 120  # a close reason must fit a 125-byte control frame
# A frame is first decoded on the event loop within this many elements (an observation holds a few dozen; what the
# loop may stall for: docs/SERVING.md), and only frames of at most _INLINE_DECODE_BYTES; anything bigger is decoded
# on a thread within --max-frame-elements, so a heavy frame never stalls the other sessions for its whole decoding.
_INLINE_DECODE_ELEMENTS = 4096
_INLINE_DECODE_BYTES = 1 << 20


class WebsocketTransport:
    def __init__(self, core: Core) -> None:
        self.core = core
        self.meta_frame = packb(core.meta_dict)

    def serve(self, host: str, port: int, ssl: Any = None) -> Any:
        """The websockets server (an async context manager) on host:port, with every bound of the config."""
        cfg = self.core.config
        return serve(
            self.handle_connection, host, port,
            process_request=make_process_request(self.core), max_size=cfg.max_frame_bytes,
            max_queue=cfg.max_queued_frames,  # bounds a session's memory: frames x max_frame_bytes
            compression=None,  # frames are mostly raw pixels: deflate costs CPU and saves little
            create_connection=connection_class(cfg.max_write_buffer_bytes, self.core.count_cut),
            ping_interval=cfg.ping_interval_s, ping_timeout=cfg.ping_timeout_s, ssl=ssl,
        )

    @staticmethod
    async def close(server: Server) -> None:
        """The drain ends: every open session closes with 1001."""
        server.close(close_connections=True, code=1001, reason="server shutting down")
        await server.wait_closed()

    async def handle_connection(self, ws: ServerConnection) -> None:
        core = self.core
        session = Session(ws, core.store, core.default_demo)
        refusal = core.admission(session)
        if refusal is not None:  # the handshake check can race with other handshakes
            core.metrics.count_error("overloaded", "websocket")
            session.close()
            await ws.close(1013, _close_reason(refusal))
            return
        core.open_session(session)
        try:
            await ws.send(self.meta_frame)
            async for frame in ws:
                if not await core.serve_request(session, partial(self._decode, frame), partial(self._deliver, ws)):
                    break
        except ConnectionClosed as exc:
            if exc.sent is not None and exc.sent.code == 1009:  # websockets refused an oversized frame
                core.metrics.count_error("frame_too_large", "websocket")
        finally:
            core.close_session(session)

    async def _deliver(self, ws: ServerConnection, outcome: Outcome) -> bool:
        """Send one request's outcome on a websocket; False when the connection is closed after it."""
        if outcome.draining:  # not answered: the client reconnects (another replica) and sends it again
            await ws.close(1001, "server shutting down")
            return False
        if outcome.error is None:
            await ws.send(packb(outcome.reply))
            return True
        await ws.send(error_text(outcome.error, outcome.request_id))
        if outcome.close:  # a protocol violation: the error frame, then the close
            await ws.close(1008, _close_reason(f"{outcome.error.code}: {outcome.error}"))
            return False
        return True

    async def _decode(self, frame: bytes | str) -> Any:
        """unpackb within the frame limits: on the loop when the frame is small and holds few elements (every
        observation), else on a thread (see _INLINE_DECODE_ELEMENTS)."""
        if isinstance(frame, str):
            raise ProtocolError("expected binary msgpack frames, got a text frame")
        limit, max_bytes = self.core.config.max_frame_elements, self.core.config.max_frame_bytes
        if len(frame) <= _INLINE_DECODE_BYTES:
            try:
                return unpackb(frame, max_bytes=max_bytes, max_elements=min(limit, _INLINE_DECODE_ELEMENTS))
            except FrameBudgetError:
                if limit <= _INLINE_DECODE_ELEMENTS:
                    raise
        return await asyncio.to_thread(unpackb, frame, max_bytes, limit)


def _close_reason(text: str) -> str:
    return text.encode()[:_CLOSE_REASON_BYTES].decode(errors="ignore")
