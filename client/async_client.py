"""`AsyncContextFlowClient`: the asyncio twin of ContextFlowClient (same behaviour, same errors). No torch.

    async with AsyncContextFlowClient("ws://gpu-box:8000") as client:   # or grpc://; or: await ...connect(url)
        await client.set_demo(episode)
        actions = await client.infer(obs)
"""

from __future__ import annotations

import asyncio
from typing import Any

import numpy as np
from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.protocol import State

from ..protocol import Episode, Metadata
from . import wire
from .errors import ConnectionLostError, DemoEvictedError, ReceiveTimeoutError, ServerError
from .sync_client import _close_info


class AsyncContextFlowClient:
    def __init__(
        self, url: str, api_key: str | None = None, timeout: float = 30.0, connect_timeout: float = 10.0,
        backoff: wire.Backoff | None = None,
    ) -> None:
        """Does not connect: use `await AsyncContextFlowClient.connect(...)` or `await client.open()`."""
        self.url, self.api_key, self.timeout, self.connect_timeout = url, api_key, timeout, connect_timeout
        self.backoff = backoff or wire.Backoff()
        self._ws: Any = None  # websockets' ClientConnection, or an AsyncGrpcConnection for grpc:// URLs
        self._lock_made: asyncio.Lock | None = None
        self._episode: Episode | dict | None = None
        self._demo: bytes | None = None
        self.metadata: dict[str, Any] = {}
        self.meta: Metadata | None = None
        self.last_reply: dict[str, Any] = {}

    @property
    def _lock(self) -> asyncio.Lock:
        # Made on first use, inside the running loop: before Python 3.10 a Lock binds to the event loop current when
        # it is created, and a client made outside asyncio.run() would then fail once two calls contend for it.
        if self._lock_made is None:
            self._lock_made = asyncio.Lock()
        return self._lock_made

    @classmethod
    async def connect(cls, url: str, **kwargs: Any) -> "AsyncContextFlowClient":
        client = cls(url, **kwargs)
        await client.open()
        return client

    async def open(self) -> None:
        async with self._lock:
            await self._ensure_connected()

    # ------------------------------------------------------------ public API

    async def set_demo(self, episode: Episode | dict) -> dict[str, Any]:
        async with self._lock:
            await self._ensure_connected()
            # resizing: off the loop (run_in_executor, as asyncio.to_thread needs Python 3.9)
            frame = await asyncio.get_running_loop().run_in_executor(None, wire.demo_frame, episode, self.meta)
            wire.check_size(frame, self.meta)
            reply = await self._request(frame)
            self._episode, self._demo = episode, frame
            return reply

    async def infer(self, obs: dict[str, Any], seed: int | None = None,
                    rtc: dict[str, Any] | None = None) -> np.ndarray:
        async with self._lock:
            await self._ensure_connected()
            frame = wire.infer_frame(obs, self.meta, seed, rtc)
            wire.check_size(frame, self.meta)
            try:
                reply = await self._request(frame)
            except DemoEvictedError:
                if self._demo is None:
                    raise
                await self._request(self._demo)
                reply = await self._request(frame)
            self.last_reply = reply
            return wire.actions_of(reply)

    @property
    def server_timing(self) -> dict[str, float]:
        return self.last_reply.get("server_timing", {})

    async def reset(self) -> None:
        async with self._lock:
            self._episode = self._demo = None
            await self._ensure_connected()
            await self._request(wire.RESET_FRAME)

    async def close(self) -> None:
        async with self._lock:
            await self._drop()

    async def __aenter__(self) -> "AsyncContextFlowClient":
        if self._ws is None:
            await self.open()
        return self

    async def __aexit__(self, *exc: Any) -> None:
        await self.close()

    # ------------------------------------------------------------ connection

    async def _request(self, frame: bytes) -> dict[str, Any]:
        for attempt in range(self.backoff.attempts + 1):
            await self._ensure_connected()
            try:
                await self._ws.send(frame)
                reply = await asyncio.wait_for(self._ws.recv(), self.timeout)
            except asyncio.TimeoutError:
                await self._drop()
                raise ReceiveTimeoutError(f"no reply from {self.url} within {self.timeout:g} s") from None
            except (ConnectionClosed, OSError) as exc:
                final = wire.final_close(*_close_info(exc))
                await self._drop()
                if final is not None:
                    raise final from None
                await asyncio.sleep(self.backoff.delay(attempt))
                continue
            try:
                return wire.decode_reply(reply)
            except ServerError as err:
                if err.code in wire.CLOSING_CODES:
                    await self._drop()
                raise
        raise ConnectionLostError(f"lost the connection to {self.url} and could not restore it")

    async def _ensure_connected(self) -> None:
        if self._ws is not None and _is_open(self._ws):
            return
        await self._drop()
        last: Exception | None = None
        for attempt in range(self.backoff.attempts + 1):
            if attempt:
                await asyncio.sleep(self.backoff.delay(attempt - 1))
            try:
                await self._open()
                return
            except (InvalidStatus, wire.Refused) as exc:
                status, body = wire.refusal(exc)
                last = wire.handshake_error(status, body)
                if status != 503:
                    raise last from None
            except (ConnectionClosed, OSError, asyncio.TimeoutError) as exc:
                last = wire.overloaded_close(*_close_info(exc)) or exc
        if isinstance(last, ServerError):
            raise last
        raise ConnectionLostError(f"cannot connect to {self.url}: {last}") from last

    async def _open(self) -> None:
        if wire.is_grpc(self.url):  # grpcio only for grpc:// URLs (contextflow-client[grpc])
            from .grpc_transport import AsyncGrpcConnection

            ws: Any = await AsyncGrpcConnection.connect(self.url, self.api_key, timeout=self.connect_timeout)
        else:
            ws = await connect(
                self.url, additional_headers=wire.auth_headers(self.api_key), compression=None, max_size=None,
                open_timeout=self.connect_timeout,
            )
        try:
            raw, meta = wire.parse_metadata(await asyncio.wait_for(ws.recv(), self.connect_timeout))
            if self.meta is not None and self._episode is not None and meta != self.meta:
                self._demo = wire.demo_frame(self._episode, meta)
            if self._demo is not None:
                await ws.send(self._demo)
                wire.decode_reply(await asyncio.wait_for(ws.recv(), self.timeout))
        except BaseException:
            await ws.close()
            raise
        self._ws, self.metadata, self.meta = ws, raw, meta

    async def _drop(self) -> None:
        if self._ws is not None:
            ws, self._ws = self._ws, None
            try:
                await ws.close()
            except Exception:
                pass


def _is_open(ws: Any) -> bool:
    # `connection.protocol.state`, not `connection.state`: websockets 13 (the last release for Python 3.8) has
    # only the former. A gRPC connection says it itself.
    protocol = getattr(ws, "protocol", None)
    return ws.open if protocol is None else protocol.state is State.OPEN
