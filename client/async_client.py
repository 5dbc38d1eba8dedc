"""`AsyncContextFlowClient`: the asyncio twin of ContextFlowClient (same behaviour, same errors: the logic of both
is client/core.py's). No torch.

    async with AsyncContextFlowClient("ws://gpu-box:8000") as client:   # or grpc://; or: await ...connect(url)
        await client.set_demo(episode)
        actions = await client.infer(obs)
"""

from __future__ import annotations

import asyncio
from typing import Any, Callable

import numpy as np
from websockets.asyncio.client import connect
from websockets.protocol import State

from ..protocol import Episode
from . import wire
from .core import ClientCore, Operation, Steps


class AsyncContextFlowClient(ClientCore):
    """Does not connect when made (AsyncContextFlowClient(url, api_key=None, timeout=30.0, connect_timeout=10.0,
    backoff=None)): use `await AsyncContextFlowClient.connect(...)` or `await client.open()`."""

    def _start(self) -> None:
        self._lock_made: asyncio.Lock | None = None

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
        await self._run(self._ensure_connected())

    # ------------------------------------------------------------ public API

    async def set_demo(self, episode: Episode | dict) -> dict[str, Any]:
        return await self._run(self._set_demo(episode))

    async def infer(self, obs: dict[str, Any], seed: int | None = None,
                    rtc: dict[str, Any] | None = None) -> np.ndarray:
        return await self._run(self._infer(obs, seed, rtc))

    async def reset(self) -> None:
        await self._run(self._reset())

    async def close(self) -> None:
        await self._run(self._drop())

    async def __aenter__(self) -> "AsyncContextFlowClient":
        if self._ws is None:
            await self.open()
        return self

    async def __aexit__(self, *exc: Any) -> None:
        await self.close()

    # ------------------------------------------------------------ I/O (client/core.py takes the decisions)

    async def _run(self, steps: Steps) -> Any:
        """core.run's twin: each step awaited."""
        async with self._lock:
            op = Operation(steps)
            while not op.done:
                op.resume(*(await _awaited(op.step)))
            return op.result

    async def _io_connect(self) -> Any:
        if wire.is_grpc(self.url):  # grpcio only for grpc:// URLs (contextflow-client[grpc])
            from .grpc_transport import AsyncGrpcConnection

            return await AsyncGrpcConnection.connect(self.url, self.api_key, timeout=self.connect_timeout)
        return await connect(
            self.url, additional_headers=wire.auth_headers(self.api_key), compression=None, max_size=None,
            open_timeout=self.connect_timeout,
        )

    def _is_open(self, conn: Any) -> bool:
        # `connection.protocol.state`, not `connection.state`: websockets 13 (the last release for Python 3.8) has
        # only the former. A gRPC connection says it itself.
        protocol = getattr(conn, "protocol", None)
        return conn.open if protocol is None else protocol.state is State.OPEN

    async def _io_send(self, conn: Any, frame: bytes) -> None:
        await conn.send(frame)

    async def _io_recv(self, conn: Any, timeout: float) -> Any:
        return await asyncio.wait_for(conn.recv(), timeout)

    async def _io_close(self, conn: Any) -> None:
        await conn.close()

    async def _io_sleep(self, seconds: float) -> None:
        await asyncio.sleep(seconds)

    async def _io_compute(self, fn: Callable[..., Any], *args: Any) -> Any:
        # a thread of the loop's default executor (asyncio.to_thread needs Python 3.9)
        return await asyncio.get_running_loop().run_in_executor(None, fn, *args)


async def _awaited(step: Callable[[], Any]) -> tuple[Any, BaseException | None]:
    try:
        return await step(), None
    except asyncio.TimeoutError as exc:  # before Python 3.11 not the builtin TimeoutError client/core.py catches
        return None, exc if isinstance(exc, TimeoutError) else TimeoutError(*exc.args)
    except BaseException as exc:
        return None, exc
