"""Request budgets (issue 37): how fast a session, or the server's probes and handshakes, may be served.

A token bucket: `rate` requests per second on average, `burst` at once. A request that finds no token is not
refused: it reserves the next one and waits for it, so its sender is served at `rate` and no faster. A session
waits before its next frame is even read (the websocket reader stops, websockets' queue fills and TCP pushes
back; a gRPC stream is not read and HTTP/2 flow control does the same), so a flooding peer costs the event loop
`rate` requests a second, whatever it sends. One that stays over its budget for `close_after_s` is closed
(`rate_limited`). Budgets are per session (one connection), never per address: behind a balancer every robot
shares one address (docs/DEPLOY.md puts per-address limits in the balancer)."""

from __future__ import annotations

import asyncio
import time
from typing import Callable

RATE_LIMITED = "rate_limited"  # the error code of a request refused, or a session closed, for its budget


class TokenBucket:
    """`rate` tokens a second up to `burst`; `reserve()` takes one and says how long to wait for it."""

    def __init__(self, rate: float, burst: float) -> None:
        self.rate, self.burst = rate, burst
        self._tokens = burst
        self._at = time.monotonic()

    def reserve(self) -> float:
        """Take a token: 0.0 when one was there, else the seconds until it is (the token is already taken: later
        callers queue behind this one)."""
        now = time.monotonic()
        self._tokens = min(self.burst, self._tokens + (now - self._at) * self.rate) - 1.0
        self._at = now
        return 0.0 if self._tokens >= 0 else -self._tokens / self.rate

    def give_back(self) -> None:
        """Undo one reservation (a caller that gives up waiting)."""
        self._tokens += 1.0

    @property
    def saved(self) -> float:
        """The share of a full burst left after the last reservation (negative: reservations queued)."""
        return self._tokens / self.burst


class SessionBudget:
    """One session's budget: `wait_s()` before each request; `sustained()` once it has been over for
    `close_after_s` without a break. A break is a request that finds half a burst saved: a sender that keeps
    up with the rate to within a few requests never saves that much, one that paused after a burst does."""

    def __init__(self, rate: float, burst: float, close_after_s: float) -> None:
        self._bucket = TokenBucket(rate, burst)
        self.close_after_s = close_after_s
        self.throttled = 0  # requests that had to wait
        self._over_since: float | None = None

    def wait_s(self) -> float:
        wait = self._bucket.reserve()
        if self._bucket.saved >= 0.5:
            self._over_since = None
        if wait:
            self.throttled += 1
            if self._over_since is None:
                self._over_since = time.monotonic()
        return wait

    def sustained(self) -> bool:
        return self._over_since is not None and time.monotonic() - self._over_since >= self.close_after_s


class SharedBudget:
    """A server-wide budget for one kind of request that has no session to charge: HTTP probes, handshakes.
    Callers wait in arrival order (each reserves the next token), so a probe behind N flooding ones waits about
    N / rate; one that would wait over `max_wait_s` is refused after that wait instead."""

    def __init__(self, rate: float, burst: float, max_wait_s: float) -> None:
        self._bucket = TokenBucket(rate, burst)
        self.max_wait_s = max_wait_s

    def reserve(self) -> tuple[float, bool]:
        """(seconds to wait, whether the request is served after them)."""
        wait = self._bucket.reserve()
        if wait <= self.max_wait_s:
            return wait, True
        self._bucket.give_back()
        return self.max_wait_s, False


async def take_turn(budget: SharedBudget | None, on_throttled: Callable[[], None]) -> bool:
    """Wait for this request's turn in a server-wide budget (None: unlimited); False: refuse it (the wait would
    have been over the budget's max_wait_s, which it waited instead). `on_throttled()` when it had to wait."""
    if budget is None:
        return True
    wait, served = budget.reserve()
    if wait:
        on_throttled()
        await asyncio.sleep(wait)
    return served
