"""The server: the transport-neutral core (server/core.py) with its transports beside it, the websocket one
(server/ws_app.py) always and gRPC (server/grpc_app.py) with --grpc-port; `App.run` serves and drains them
together. `metadata_for` and `Outcome` are the core's, re-exported here for the callers that import them from
this module."""

from __future__ import annotations

import asyncio
import ssl
import time
from typing import Any, Callable

from .core import Core, Outcome, metadata_for
from .watchdog import watch
from .ws_app import WebsocketTransport

__all__ = ["App", "Outcome", "load_tls", "metadata_for"]


class App(Core):
    async def run(self, stop: asyncio.Event, on_listening: Callable[[str, str, int], None] | None = None) -> None:
        """Serve until `stop` is set; then finish in-flight requests, close sessions with 1001 (gRPC streams with
        UNAVAILABLE), return. `on_listening(scheme, host, port)` for each transport: ws | wss, grpc | grpcs."""
        await self.start()
        cfg = self.config
        tls = load_tls(cfg.tls_cert, cfg.tls_key) if cfg.tls_cert else None
        websocket = WebsocketTransport(self)
        async with websocket.serve(cfg.host, cfg.port, ssl=tls[2] if tls else None) as server:
            grpc_transport = None
            if cfg.grpc_port is not None:  # grpcio only where it is asked for
                from .grpc_app import GrpcTransport

                grpc_transport = GrpcTransport(self)
                grpc_port = await grpc_transport.start(cfg.host, cfg.grpc_port, tls[:2] if tls else None)
            watchdog = asyncio.get_running_loop().create_task(watch(self.sessions, cfg, self.count_cut))
            host, port = server.sockets[0].getsockname()[:2]
            if on_listening is not None:
                on_listening("wss" if tls else "ws", host, port)
                if grpc_transport is not None:
                    on_listening("grpcs" if tls else "grpc", host, grpc_port)
            await stop.wait()
            self.draining = True
            server.server.close()  # stop accepting; open sessions finish what they sent
            if grpc_transport is not None:  # its port stays open: health says NOT_SERVING, new sessions are refused
                await grpc_transport.begin_drain()
            deadline = time.monotonic() + self.config.drain_timeout_s
            while self.in_flight and time.monotonic() < deadline:
                await asyncio.sleep(0.01)
            watchdog.cancel()
            if grpc_transport is not None:
                await grpc_transport.close()
            await websocket.close(server)
        await self.batcher.stop()
        self.worker.shutdown()


def load_tls(cert: Any, key: Any) -> tuple[bytes, bytes, ssl.SSLContext]:
    """--tls-cert/--tls-key: (certificate chain PEM, private key PEM) for gRPC, the SSLContext for websockets."""
    context = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    context.load_cert_chain(str(cert), str(key))
    with open(cert, "rb") as c, open(key, "rb") as k:
        return c.read(), k.read(), context
