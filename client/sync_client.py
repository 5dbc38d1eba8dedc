"""`ContextFlowClient`: the blocking client a robot loop calls (websockets.sync). No torch.

    with ContextFlowClient("ws://gpu-box:8000") as client:   # or "grpc://gpu-box:50051" (contextflow-client[grpc])
        client.set_demo(episode)          # once per task
        actions = client.infer(obs)       # every replan -> float32 [H, action_dim]

Dropped connections are re-opened with backoff and the demo re-sent; an evicted demo is re-sent and the
request retried once. One request at a time per client (a lock keeps replies paired with requests); the thread
that waits for a reply reads it off the socket itself (client/transport.py), one thread wake-up fewer per request
than websockets' sync client."""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np
from websockets.exceptions import ConnectionClosed, InvalidStatus

from ..protocol import Episode, Metadata
from . import wire
from .errors import ConnectionLostError, DemoEvictedError, ReceiveTimeoutError, ServerError
from .transport import Connection


class ContextFlowClient:
    def __init__(
        self, url: str, api_key: str | None = None, timeout: float = 30.0, connect_timeout: float = 10.0,
        backoff: wire.Backoff | None = None,
    ) -> None:
        self.url, self.api_key, self.timeout, self.connect_timeout = url, api_key, timeout, connect_timeout
        self.backoff = backoff or wire.Backoff()
        self._ws: Any = None  # a websocket Connection, or a GrpcConnection for grpc:// URLs
        self._lock = threading.Lock()
        self._episode: Episode | dict | None = None  # kept to re-prepare the demo if a new server differs
        self._demo: bytes | None = None  # the prepared set_demo frame, re-sent after reconnects
        self.metadata: dict[str, Any] = {}
        self.meta: Metadata | None = None
        self.last_reply: dict[str, Any] = {}
        with self._lock:
            self._ensure_connected()

    # ------------------------------------------------------------ public API

    def set_demo(self, episode: Episode | dict) -> dict[str, Any]:
        """Subsample and resize per the server's metadata, send, and remember it for reconnects."""
        with self._lock:
            self._ensure_connected()
            frame = wire.demo_frame(episode, self.meta)
            wire.check_size(frame, self.meta)
            reply = self._request(frame)
            self._episode, self._demo = episode, frame
            return reply

    def infer(self, obs: dict[str, Any], seed: int | None = None, rtc: dict[str, Any] | None = None) -> np.ndarray:
        """float32 [action_horizon, action_dim] in robot units. `seed` makes the flow noise reproducible. `rtc`:
        real-time chunking, {"prev_actions": [n, action_dim], "delay": d, "horizon": s} (docs/PROTOCOL.md §5.1.1;
        needs "rtc" in the metadata's "features"); ChunkExecutor(mode="rtc") fills it in."""
        with self._lock:
            self._ensure_connected()
            frame = wire.infer_frame(obs, self.meta, seed, rtc)
            wire.check_size(frame, self.meta)
            try:
                reply = self._request(frame)
            except DemoEvictedError:
                if self._demo is None:
                    raise
                self._request(self._demo)
                reply = self._request(frame)
            self.last_reply = reply
            return wire.actions_of(reply)

    @property
    def server_timing(self) -> dict[str, float]:
        return self.last_reply.get("server_timing", {})

    def reset(self) -> None:
        """Forget the demo, here and on the server (which falls back to its --default-demo, if any)."""
        with self._lock:
            self._episode = self._demo = None
            self._ensure_connected()
            self._request(wire.RESET_FRAME)

    def close(self) -> None:
        with self._lock:
            if self._ws is not None:
                self._ws.close()
                self._ws = None

    def __enter__(self) -> "ContextFlowClient":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # ------------------------------------------------------------ connection

    def _request(self, frame: bytes) -> dict[str, Any]:
        """Send one frame and read its reply, reconnecting (and re-sending the demo) if the link drops."""
        for attempt in range(self.backoff.attempts + 1):
            self._ensure_connected()
            try:
                self._ws.send(frame)
                reply = self._ws.recv(timeout=self.timeout)
            except TimeoutError:
                self._drop()
                raise ReceiveTimeoutError(f"no reply from {self.url} within {self.timeout:g} s") from None
            except (ConnectionClosed, OSError) as exc:
                final = wire.final_close(*_close_info(exc))
                self._drop()
                if final is not None:
                    raise final from None
                time.sleep(self.backoff.delay(attempt))
                continue
            try:
                return wire.decode_reply(reply)
            except ServerError as err:
                if err.code in wire.CLOSING_CODES:  # the server closes after these: start afresh next time
                    self._drop()
                raise
        raise ConnectionLostError(f"lost the connection to {self.url} and could not restore it")

    def _ensure_connected(self) -> None:
        if self._ws is not None and self._ws.open:
            return
        self._drop()
        last: Exception | None = None
        for attempt in range(self.backoff.attempts + 1):
            if attempt:
                time.sleep(self.backoff.delay(attempt - 1))
            try:
                self._open()
                return
            except (InvalidStatus, wire.Refused) as exc:
                status, body = wire.refusal(exc)
                last = wire.handshake_error(status, body)
                if status != 503:  # only "full"/"shutting down" may pass
                    raise last from None
            except (ConnectionClosed, OSError, TimeoutError) as exc:
                last = wire.overloaded_close(*_close_info(exc)) or exc
        if isinstance(last, ServerError):
            raise last
        raise ConnectionLostError(f"cannot connect to {self.url}: {last}") from last

    def _open(self) -> None:
        if wire.is_grpc(self.url):  # grpcio only for grpc:// URLs (contextflow-client[grpc])
            from .grpc_transport import GrpcConnection

            ws: Any = GrpcConnection.connect(self.url, self.api_key, timeout=self.connect_timeout)
        else:
            ws = Connection.connect(self.url, headers=wire.auth_headers(self.api_key), timeout=self.connect_timeout)
        try:
            raw, meta = wire.parse_metadata(ws.recv(timeout=self.connect_timeout))
            if self.meta is not None and self._episode is not None and meta != self.meta:
                self._demo = wire.demo_frame(self._episode, meta)  # another model behind the URL now
            if self._demo is not None:  # a new session knows nothing: restore the demo first
                ws.send(self._demo)
                wire.decode_reply(ws.recv(timeout=self.timeout))
        except BaseException:
            ws.close()
            raise
        self._ws, self.metadata, self.meta = ws, raw, meta

    def _drop(self) -> None:
        if self._ws is not None:
            try:
                self._ws.close()
            except Exception:
                pass
            self._ws = None


def _close_info(exc: Exception) -> tuple[int | None, str | None]:
    if isinstance(exc, ConnectionClosed) and exc.rcvd is not None:
        return exc.rcvd.code, exc.rcvd.reason
    return None, None
