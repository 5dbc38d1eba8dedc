"""`ContextFlowClient`: the blocking client a robot loop calls (websockets.sync). No torch.

    with ContextFlowClient("ws://gpu-box:8000") as client:   # or "grpc://gpu-box:50051" (contextflow-client[grpc])
        client.set_demo(episode)          # once per task
        actions = client.infer(obs)       # every replan -> float32 [H, action_dim]

Dropped connections are re-opened with backoff and the demo re-sent; an evicted demo is re-sent and the
request retried once (client/core.py, shared with the async client). One request at a time per client (a lock
keeps replies paired with requests); the thread that waits for a reply reads it off the socket itself
(client/transport.py), one thread wake-up fewer per request than websockets' sync client."""

from __future__ import annotations

import threading
import time
from typing import Any, Callable

import numpy as np

from ..protocol import Episode
from . import wire
from .core import ClientCore, Steps, run
from .transport import Connection


class ContextFlowClient(ClientCore):
    """Connects when made: ContextFlowClient(url, api_key=None, timeout=30.0, connect_timeout=10.0, backoff=None)."""

    def _start(self) -> None:
        self._lock = threading.Lock()
        self._run(self._ensure_connected())

    # ------------------------------------------------------------ public API

    def set_demo(self, episode: Episode | dict) -> dict[str, Any]:
        """Subsample and resize per the server's metadata, send, and remember it for reconnects."""
        return self._run(self._set_demo(episode))

    def infer(self, obs: dict[str, Any], seed: int | None = None, rtc: dict[str, Any] | None = None) -> np.ndarray:
        """float32 [action_horizon, action_dim] in robot units. `seed` makes the flow noise reproducible. `rtc`:
        real-time chunking, {"prev_actions": [n, action_dim], "delay": d, "horizon": s} (docs/PROTOCOL.md §5.1.1;
        needs "rtc" in the metadata's "features"); ChunkExecutor(mode="rtc") fills it in."""
        return self._run(self._infer(obs, seed, rtc))

    def reset(self) -> None:
        """Forget the demo, here and on the server (which falls back to its --default-demo, if any)."""
        self._run(self._reset())

    def close(self) -> None:
        self._run(self._drop())

    def __enter__(self) -> "ContextFlowClient":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # ------------------------------------------------------------ I/O (client/core.py takes the decisions)

    def _run(self, steps: Steps) -> Any:
        with self._lock:
            return run(steps)

    def _io_connect(self) -> Any:
        if wire.is_grpc(self.url):  # grpcio only for grpc:// URLs (contextflow-client[grpc])
            from .grpc_transport import GrpcConnection

            return GrpcConnection.connect(self.url, self.api_key, timeout=self.connect_timeout)
        return Connection.connect(self.url, headers=wire.auth_headers(self.api_key), timeout=self.connect_timeout)

    def _is_open(self, conn: Any) -> bool:
        return conn.open

    def _io_send(self, conn: Any, frame: bytes) -> None:
        conn.send(frame)

    def _io_recv(self, conn: Any, timeout: float) -> Any:
        return conn.recv(timeout=timeout)

    def _io_close(self, conn: Any) -> None:
        conn.close()

    def _io_sleep(self, seconds: float) -> None:
        time.sleep(seconds)

    def _io_compute(self, fn: Callable[..., Any], *args: Any) -> Any:
        return fn(*args)
