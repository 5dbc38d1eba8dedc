"""Plain HTTP on the websocket port, answered during the handshake: /healthz, /metrics, auth, admission."""

from __future__ import annotations

import hmac
from functools import partial
from http import HTTPStatus
from typing import TYPE_CHECKING

from websockets.asyncio.server import ServerConnection
from websockets.http11 import Request, Response

from .budget import RATE_LIMITED, take_turn
from .limits import refuse_connection

if TYPE_CHECKING:
    from .core import Core

PROMETHEUS_CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"
_SCHEMES = ("api-key", "bearer")


def authorized(header: str | None, token: str) -> bool:
    """`Authorization: Api-Key <token>` (openpi's client) or `Bearer <token>`, compared in constant time."""
    if not header:
        return False
    scheme, _, value = header.strip().partition(" ")
    return scheme.lower() in _SCHEMES and hmac.compare_digest(value.strip().encode(), token.encode())


def make_process_request(app: "Core"):
    throttled = partial(app.metrics.throttled_requests.inc, "http")

    async def process_request(connection: ServerConnection, request: Request) -> Response | None:
        path = request.path.split("?", 1)[0]
        probe = path in ("/healthz", "/metrics")
        # Each probe and each handshake is a connection of its own: their budgets are the server's, one for each
        # (a flood of either waits in line and delays the other kind not at all; server/budget.py).
        if not await take_turn(app.probe_budget if probe else app.handshake_budget, throttled):
            app.metrics.count_error(RATE_LIMITED, "websocket")
            what, flag = ("probes", "--probe-rate") if probe else ("handshakes", "--handshake-rate")
            return connection.respond(HTTPStatus.TOO_MANY_REQUESTS,
                                      f"rate_limited: too many {what} at once ({flag}); retry later\n")
        async with app.worker.between_calls():  # a probe or a handshake does not need the model: its calls go first
            return answer(connection, request, path)

    def answer(connection: ServerConnection, request: Request, path: str) -> Response | None:
        # Probes and scrapers carry no token: /healthz and /metrics stay open (they reveal no session data).
        if path == "/healthz":
            if app.ready and not app.draining:
                if app.loaded.weights == "random":  # up, but not a policy: probes pass, people reading it are told
                    return connection.respond(HTTPStatus.OK, f"ok: RANDOM WEIGHTS ({app.loaded.source}), "
                                                             "not a trained policy\n")
                return connection.respond(HTTPStatus.OK, "ok\n")
            return connection.respond(HTTPStatus.SERVICE_UNAVAILABLE, "draining\n" if app.draining else "loading\n")
        if path == "/metrics":
            response = connection.respond(HTTPStatus.OK, app.metrics.render())
            del response.headers["Content-Type"]
            response.headers["Content-Type"] = PROMETHEUS_CONTENT_TYPE
            return response
        token = app.config.auth_token
        values = request.headers.get_all("Authorization")
        if token and not (len(values) == 1 and authorized(values[0], token)):
            app.metrics.count_error("unauthorized", "websocket")
            return connection.respond(
                HTTPStatus.UNAUTHORIZED, "unauthorized: send 'Authorization: Api-Key <token>' or 'Bearer <token>'\n"
            )
        address = connection.remote_address[0] if connection.remote_address else None
        refusal = refuse_connection(app.ready, app.draining, app.sessions, address,
                                    app.config.max_sessions_per_address)
        if refusal is not None:
            app.metrics.count_error("overloaded", "websocket")
            return connection.respond(*refusal)
        return None

    return process_request
