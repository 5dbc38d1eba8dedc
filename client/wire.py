"""What the sync and async clients share: frames out, replies in, close codes, backoff. No I/O here."""

from __future__ import annotations

import random
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..protocol import (
    OP_KEY, ContextFlowError, Episode, Metadata, make_set_demo, packb, parse_episode, parse_observation, unpackb,
)
from .errors import BadFrameError, FrameTooLargeError, OverloadedError, ServerError, error_for, server_error

# Error codes after which the server closes the connection.
CLOSING_CODES = ("bad_frame", "frame_too_large", "rate_limited")
# Close codes after which sending the same frame again cannot help (our frame was the problem).
_FINAL_CLOSES = {1003: "bad_frame", 1007: "bad_frame", 1008: "bad_frame", 1009: "frame_too_large"}


@dataclass
class Backoff:
    """Reconnect delays: first, doubling up to `max_s`, with jitter so robots do not reconnect in lockstep."""

    attempts: int = 5
    first_s: float = 0.1
    max_s: float = 2.0

    def delay(self, attempt: int) -> float:
        return min(self.max_s, self.first_s * 2**attempt) * random.uniform(0.5, 1.0)


def demo_frame(episode: Episode | dict, meta: Metadata) -> bytes:
    """set_demo frame: subsampled and resized here (protocol.parse_episode), so a long demo travels as a few MB."""
    wire = episode.to_wire() if isinstance(episode, Episode) else episode
    return packb(make_set_demo(_checked(parse_episode, wire, meta)))


def infer_frame(obs: dict[str, Any], meta: Metadata, seed: int | None = None,
                rtc: dict[str, Any] | None = None) -> bytes:
    """Observation frame, validated and resized to the model's image size here (protocol.parse_observation): any
    accepted layout goes out in ours, and a 224x224 camera frame for a 32x32 model travels as 3 KB, not 150 KB.
    `rtc`: the request's real-time chunking map (prev_actions, delay, horizon[, beta, jacobian]), checked here too."""
    return packb(infer_message(obs, meta, seed, rtc))


def infer_message(obs: dict[str, Any], meta: Metadata, seed: int | None = None,
                  rtc: dict[str, Any] | None = None, localize: bool = False) -> dict[str, Any]:
    """infer_frame's map before msgpack: what a gRPC connection turns into its Request directly. `localize`: the
    server localizes the demo's objects on this observation (an episode's first), so where it localizes on larger
    images than the model reads (Metadata.localize_size) the images go at that size."""
    if OP_KEY in obs:
        raise ValueError(f"an observation may not carry the reserved key {OP_KEY!r}")
    extra = {k: v for k, v in (("seed", seed), ("rtc", rtc)) if v is not None}
    parsed = _checked(parse_observation, {**obs, **extra} if extra else obs, meta)
    size = meta.localize_size if localize else None
    images = parsed.images if size is None else {cam: parsed.view(cam, size) for cam in parsed.images}
    out: dict[str, Any] = {"images": images, "state": parsed.state}
    for key in ("prompt", "seed", "demo_id"):
        if getattr(parsed, key) is not None:
            out[key] = getattr(parsed, key)
    if parsed.rtc is not None:
        out["rtc"] = parsed.rtc.to_wire()
    if parsed.episode_start:
        out["episode_start"] = True
    if parsed.carried is not None:
        out["retarget"] = parsed.carried.to_wire()
    return out


def encode(message: dict[str, Any], url: str) -> Any:
    """A request's map as the URL's transport sends it: msgpack bytes, or for grpc:// the protobuf Request built
    from the map directly (no msgpack round trip; grpcio is imported only then)."""
    if is_grpc(url):
        from ..protocol.grpc_wire import request_proto

        return request_proto(message)
    return packb(message)


def _checked(parse: Any, value: Any, meta: Metadata) -> Any:
    # Refused here as the server would refuse it, with the same typed error.
    try:
        return parse(value, meta)
    except ContextFlowError as err:
        raise error_for(err.code, err.message, err.field) from None


RESET_FRAME = packb({OP_KEY: "reset"})


def check_size(frame: Any, meta: Metadata) -> None:
    """A frame's bytes, or a gRPC Request's serialized size, within the server's max_frame_bytes."""
    limit = meta.limits.max_frame_bytes
    size = len(frame) if isinstance(frame, (bytes, bytearray)) else frame.ByteSize()
    if size > limit:
        raise FrameTooLargeError(f"frame of {size} bytes exceeds the server's limit of {limit}",
                                 code="frame_too_large")


def decode_reply(frame: bytes | str | dict) -> dict[str, Any]:
    """A reply dict, or the typed ServerError of an error text frame (raised). A gRPC connection hands over the
    reply's map itself (client/grpc_transport.py)."""
    if isinstance(frame, str):
        raise server_error(frame)
    reply = frame if isinstance(frame, dict) else unpackb(frame, max_bytes=None)
    if not isinstance(reply, dict):
        raise ServerError(f"expected a map from the server, got {type(reply).__name__}", code="bad_frame")
    return reply


def actions_of(reply: dict[str, Any]) -> np.ndarray:
    actions = reply.get("actions")
    if not isinstance(actions, np.ndarray):
        raise ServerError("the server's reply carries no actions array", "actions", code="internal")
    return np.array(actions, dtype=np.float32)  # a writable copy, off the frame buffer


def final_close(code: int | None, reason: str | None) -> ServerError | None:
    """The error for a close after which retrying the same frame is pointless, else None (reconnect)."""
    if code in _FINAL_CLOSES:
        cls_code = _FINAL_CLOSES[code]
        cls = FrameTooLargeError if cls_code == "frame_too_large" else BadFrameError
        return cls(f"server closed the connection ({code}): {reason or 'no reason given'}", code=cls_code)
    return None


def overloaded_close(code: int | None, reason: str | None) -> OverloadedError | None:
    """1013 (try again later): the server was full when this session arrived."""
    return OverloadedError(reason or "server full", code="overloaded") if code == 1013 else None


def handshake_error(status: int, body: bytes | None) -> ServerError:
    text = (body or b"").decode(errors="replace").strip() or f"HTTP {status}"
    if status in (401, 403):
        return error_for("unauthorized", text)
    if status in (429, 503):  # 429: over the server's --handshake-rate or --probe-rate
        return OverloadedError(text, code="overloaded")
    return ServerError(f"handshake refused with HTTP {status}: {text}", code="internal")


def parse_metadata(frame: bytes | str | dict) -> tuple[dict[str, Any], Metadata]:
    if isinstance(frame, str):
        raise server_error(frame)
    raw = frame if isinstance(frame, dict) else unpackb(frame, max_bytes=None)
    try:
        return raw, Metadata.from_dict(raw)
    except ContextFlowError as err:  # e.g. incompatible_protocol: the typed client error
        raise error_for(err.code, err.message, err.field) from None


class Refused(Exception):
    """A gRPC server refused the session as the websocket handshake would have, by this HTTP status (401: wrong
    token; 503: full or shutting down, worth retrying); the clients treat it as they treat websockets'
    InvalidStatus."""

    def __init__(self, status: int, body: bytes) -> None:
        super().__init__(f"HTTP {status}: {body.decode(errors='replace')}")
        self.status, self.body = status, body


def refusal(exc: Exception) -> tuple[int, bytes | None]:
    """(status, body) of a refused session: websockets' InvalidStatus or a gRPC Refused."""
    if isinstance(exc, Refused):
        return exc.status, exc.body
    return exc.response.status_code, exc.response.body


def is_grpc(url: str) -> bool:
    return url.startswith(("grpc://", "grpcs://"))


def auth_headers(api_key: str | None) -> dict[str, str] | None:
    return {"Authorization": f"Api-Key {api_key}"} if api_key else None
