"""The thin clients robots and simulators use (numpy, msgpack, websockets; never torch)."""

from .async_client import AsyncContextFlowClient
from .errors import (
    BadFrameError,
    ConnectionLostError,
    DemoEvictedError,
    FrameTooLargeError,
    IncompatibleProtocolError,
    InternalServerError,
    InvalidRequestError,
    NoDemoError,
    OverloadedError,
    ReceiveTimeoutError,
    RetargetUnsureError,
    ServerError,
    ServerTimeoutError,
    UnauthorizedError,
)
from .executor import ChunkExecutor
from .sync_client import ContextFlowClient
from .wire import Backoff

__all__ = [
    "AsyncContextFlowClient", "Backoff", "BadFrameError", "ChunkExecutor", "ConnectionLostError", "ContextFlowClient",
    "DemoEvictedError", "FrameTooLargeError", "IncompatibleProtocolError", "InternalServerError",
    "InvalidRequestError", "NoDemoError", "OverloadedError", "ReceiveTimeoutError", "RetargetUnsureError", "ServerError",
    "ServerTimeoutError", "UnauthorizedError",
]
