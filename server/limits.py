"""What may come in: the limits published in the metadata and the admission check for new connections."""

from __future__ import annotations

from http import HTTPStatus
from typing import Any

from ..protocol import Limits
from .config import ServerConfig
from .sessions import SessionRegistry


def protocol_limits(config: ServerConfig) -> Limits:
    """The bounds the protocol validators enforce (frame size here; array/prompt bounds keep their defaults)."""
    return Limits(max_frame_bytes=config.max_frame_bytes, max_frame_elements=config.max_frame_elements)


def published_limits(config: ServerConfig) -> dict[str, Any]:
    """metadata["limits"]: the protocol's bounds plus this server's own, so a client can plan around them."""
    return {
        **protocol_limits(config).to_dict(),
        "max_sessions": config.max_sessions,
        "cache_bytes": config.cache_bytes,
        "request_timeout_s": config.request_timeout_s,
        "max_batch": config.max_batch,
        "idle_timeout_s": config.idle_timeout_s,
        "max_sessions_per_address": config.max_sessions_per_address,
        "session_rate": config.session_rate,
        "session_burst": config.session_burst,
        "rate_close_after_s": config.rate_close_after_s,
        "probe_rate": config.probe_rate,
        "handshake_rate": config.handshake_rate,
    }


def refuse_connection(ready: bool, draining: bool, sessions: SessionRegistry, address: str | None = None,
                      per_address: int = 0) -> tuple[HTTPStatus, str] | None:
    """Why a new session cannot open now (answered as HTTP 503 before the upgrade), or None."""
    if draining:
        return HTTPStatus.SERVICE_UNAVAILABLE, "server is shutting down; connect to another replica\n"
    if not ready:
        return HTTPStatus.SERVICE_UNAVAILABLE, "server is loading the model; retry shortly\n"
    if sessions.full:
        full = f"server full: {len(sessions)} of {sessions.max_sessions} sessions open (--max-sessions)\n"
        return HTTPStatus.SERVICE_UNAVAILABLE, full
    if per_address and sessions.from_address(address) >= per_address:
        mine = f"too many sessions from {address}: {per_address} open (--max-sessions-per-address)\n"
        return HTTPStatus.SERVICE_UNAVAILABLE, mine
    return None
