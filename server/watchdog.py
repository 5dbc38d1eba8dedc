"""Connections that hold the server without using it are cut: a write buffer over its limit, a peer that stopped
reading, an idle session.

websockets answers every ping with a pong written without flow control, and its keepalive waits for the write
buffer to drain before it even sends its ping, so a peer that pings and never reads grows the server without bound
and is never cut by the keepalive. Here every chunk read is followed by a look at the write buffer (pongs
included): past `max_write_buffer_bytes` the connection is failed at once (a close frame 1008 is queued and the
TCP connection dropped: the peer is not reading it). A watch task cuts, once a second or faster, a peer whose write
buffer has not drained for `ping_timeout_s` (replies unread: 1011, as the keepalive would) and closes sessions that
sent no frame for `idle_timeout_s` (1000)."""

from __future__ import annotations

import asyncio
import logging
import time
from typing import Callable

from websockets.asyncio.server import ServerConnection
from websockets.protocol import State

from .config import ServerConfig
from .sessions import SessionRegistry

log = logging.getLogger("contextflow.server")


class BoundedConnection(ServerConnection):
    """A ServerConnection whose pending writes stay under `max_write_buffer` bytes; see `connection_class`."""

    max_write_buffer = 2**20
    on_cut: Callable[[str], None] = staticmethod(lambda why: None)

    def data_received(self, data: bytes) -> None:
        super().data_received(data)  # may queue pongs (and close replies) without flow control
        size = self.transport.get_write_buffer_size()
        if size > self.max_write_buffer:
            self.cut(1008, f"write buffer over {self.max_write_buffer} bytes (--max-write-buffer): peer does not "
                           "read", "write_buffer_full")

    def cut(self, code: int, reason: str, why: str) -> None:
        """Fail the connection now: queue the close frame, drop the TCP connection (no closing handshake, which a
        peer that does not read would never complete)."""
        if self.transport.is_closing():
            return
        log.warning("closing connection from %s: %s", self.remote_address, reason)
        self.on_cut(why)
        try:
            self.protocol.fail(code, reason)
            self.send_data()
        except Exception:  # the close frame is a courtesy; dropping the connection is the point
            pass
        self.transport.abort()


def connection_class(max_write_buffer: int, on_cut: Callable[[str], None]) -> type[BoundedConnection]:
    """serve(create_connection=...) for this server's limit and metrics."""
    return type("BoundedConnection", (BoundedConnection,), {"max_write_buffer": max_write_buffer,
                                                             "on_cut": staticmethod(on_cut)})


async def watch(sessions: SessionRegistry, config: ServerConfig, on_cut: Callable[..., None]) -> None:
    """Run until cancelled: cut stalled readers, close idle sessions (of both transports). `on_cut(why[,
    transport])` counts each."""
    timeouts = [t for t in (config.ping_timeout_s, config.idle_timeout_s) if t]
    period = max(0.05, min(1.0, min(timeouts) / 4))
    closing: set[asyncio.Task] = set()
    while True:
        await asyncio.sleep(period)
        now = time.monotonic()
        for session in list(sessions.sessions.values()):
            ws = session.connection
            if session.transport != "websocket":  # gRPC: HTTP/2 flow control bounds its writes (server/grpc_app.py)
                if config.idle_timeout_s and not session.busy and now - session.last_frame > config.idle_timeout_s:
                    on_cut("idle_timeout", session.transport)
                    ws.end("idle_timeout", f"idle for {config.idle_timeout_s:g} s (--idle-timeout)")
                continue
            if ws.state is not State.OPEN:
                continue
            if ws.transport.get_write_buffer_size() == 0:
                session.unread_since = None
            elif session.unread_since is None:
                session.unread_since = now
            elif now - session.unread_since > config.ping_timeout_s:
                ws.cut(1011, f"peer does not read: replies unread for {config.ping_timeout_s:g} s", "not_reading")
                continue
            if config.idle_timeout_s and not session.busy and now - session.last_frame > config.idle_timeout_s:
                on_cut("idle_timeout")
                task = asyncio.create_task(ws.close(1000, f"idle for {config.idle_timeout_s:g} s (--idle-timeout)"))
                closing.add(task)
                task.add_done_callback(closing.discard)
