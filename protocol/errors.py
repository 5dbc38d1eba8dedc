"""Errors that cross the wire: a code a program can branch on, a message a person can act on, the field at fault."""

from __future__ import annotations

from typing import Any


class ContextFlowError(Exception):
    """Base of every error the protocol names. `code` is stable; `message` is for people."""

    code = "internal"

    def __init__(self, message: str, field: str | None = None, code: str | None = None) -> None:
        super().__init__(message if field is None else f"{field}: {message}")
        self.message = message
        self.field = field
        if code is not None:
            self.code = code

    def to_dict(self) -> dict[str, Any]:
        return {"error": {"code": self.code, "message": self.message, "field": self.field}}


class ProtocolError(ContextFlowError):
    """The frame itself is broken (not msgpack, too large, a forbidden dtype): the connection is closed."""

    code = "bad_frame"


class ValidationError(ContextFlowError):
    """A field of a well-formed message is wrong: the request is refused and the session stays open."""

    code = "invalid_field"


def expected(field: str, what: str, got: Any) -> ValidationError:
    """`field: expected <what>, got <got>` — the one shape of every validation message."""
    return ValidationError(f"expected {what}, got {describe(got)}", field=field)


def describe(value: Any) -> str:
    """Short description of a received value for error messages (never its whole content)."""
    shape = getattr(value, "shape", None)
    dtype = getattr(value, "dtype", None)
    if shape is not None and dtype is not None:
        return f"array {dtype.str if hasattr(dtype, 'str') else dtype} shape {list(shape)}"
    if isinstance(value, (str, bytes)):
        text = value if len(value) <= 40 else value[:40] + ("..." if isinstance(value, str) else b"...")
        return f"{type(value).__name__} {text!r}"
    if isinstance(value, (list, tuple)):
        return f"{type(value).__name__} of length {len(value)}"
    if isinstance(value, dict):
        return f"map with keys {sorted(map(str, value))[:8]}"
    return f"{type(value).__name__} {value!r}"[:80]
