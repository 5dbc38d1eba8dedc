"""Typed client errors: one class per server error code, so robot code can branch with `except NoDemoError`."""

from __future__ import annotations

from ..protocol import ContextFlowError, parse_error_text


class ServerError(ContextFlowError):
    """The server refused a request; `.code`, `.message` and `.field` are the server's."""


class InvalidRequestError(ServerError):
    """A field of the request was wrong (invalid_field, missing_field, unknown_op, unknown_camera)."""


class BadFrameError(ServerError):
    """The frame could not be decoded (bad_frame); the server closed the connection."""


class FrameTooLargeError(ServerError):
    """The frame exceeds the server's --max-frame-bytes; the server closed (or would close) the connection."""


class NoDemoError(ServerError):
    """Infer before any demo: call set_demo first (or start the server with --default-demo)."""


class DemoEvictedError(ServerError):
    """The server evicted this session's demo; the client re-sends it automatically once."""


class ServerTimeoutError(ServerError):
    """The server gave up on the request (its --request-timeout)."""


class OverloadedError(ServerError):
    """The server is full or shutting down, or this client sent faster than its budget (`rate_limited`); retry
    later or elsewhere."""


class UnauthorizedError(ServerError):
    """Wrong or missing token (the server's --auth-token)."""


class IncompatibleProtocolError(ServerError):
    """The server speaks another major protocol version."""


class RetargetUnsureError(ServerError):
    """The server's localizer is not sure where the demo's object is and the checkpoint's sampling.json refuses
    such episodes (on_uncertain / on_not_found "refuse"): the robot should not move; check the scene, then start the
    episode again (`episode_start`)."""


class InternalServerError(ServerError):
    """A server bug; the server log has the details."""


class ReceiveTimeoutError(ContextFlowError, TimeoutError):
    """No reply within the client's timeout; the connection is dropped so a late reply cannot be misread."""

    code = "timeout"


class ConnectionLostError(ContextFlowError, ConnectionError):
    """The server could not be reached again after the configured reconnect attempts."""

    code = "unavailable"


_BY_CODE: dict[str, type[ServerError]] = {
    "invalid_field": InvalidRequestError,
    "missing_field": InvalidRequestError,
    "unknown_op": InvalidRequestError,
    "unknown_camera": InvalidRequestError,
    "bad_frame": BadFrameError,
    "frame_too_large": FrameTooLargeError,
    "no_demo": NoDemoError,
    "demo_evicted": DemoEvictedError,
    "timeout": ServerTimeoutError,
    "overloaded": OverloadedError,
    "rate_limited": OverloadedError,  # over the server's request budget: slow down, then retry
    "unauthorized": UnauthorizedError,
    "incompatible_protocol": IncompatibleProtocolError,
    "retarget_unsure": RetargetUnsureError,
    "internal": InternalServerError,
}


def error_for(code: str, message: str, field: str | None = None) -> ServerError:
    return _BY_CODE.get(code, ServerError)(message, field=field, code=code)


def server_error(text: str) -> ServerError:
    """The typed exception for one error text frame."""
    err = parse_error_text(text)
    return error_for(err.code, err.message, err.field)
