"""One connection (a websocket, or a gRPC Session stream) is one session: it names the demo it infers against (by content hash in the DemoStore)."""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass
from typing import Any

from .budget import SessionBudget
from .demo_store import DemoStore

_ids = itertools.count(1)


@dataclass
class Demo:
    key: str  # Episode.content_hash() of the subsampled, resized demo
    prompt: str  # used when an observation carries no prompt


class Session:
    def __init__(self, connection: Any, store: DemoStore, default_demo: Demo | None,
                 transport: str = "websocket") -> None:
        self.id = next(_ids)
        self.connection = connection  # a websocket ServerConnection, or server/grpc_app.py's GrpcStream
        self.transport = transport  # "websocket" | "grpc" (metrics label)
        self._store = store
        self._default = default_demo
        self.demo: Demo | None = None
        self.evicted = False  # its demo was evicted: the next infer says `demo_evicted`, not `no_demo`
        remote = getattr(connection, "remote_address", None)
        self.address = remote[0] if remote else None  # the client's IP (--max-sessions-per-address)
        self.last_frame = time.monotonic()  # when the last frame arrived or was answered (--idle-timeout)
        self.busy = 0  # frames being answered now: a session with a request in flight is not idle
        self.unread_since: float | None = None  # since when its write buffer has not drained (server/watchdog.py)
        self.budget: SessionBudget | None = None  # its request budget (server/budget.py); None: unlimited
        self.uses_model = True  # its last request was answered by the model: else its next yields to model calls
        self.localized: Any = None  # its demo's path moved to this episode's scene (server/retargeting.py)
        self.use(default_demo)

    def use(self, demo: Demo | None) -> None:
        """Point this session at a stored demo (None: none); the store counts who references what."""
        if self.demo is not None:
            self._store.release(self.demo.key)
        same = demo is not None and self.demo is not None and demo.key == self.demo.key
        # the same demo again (an openpi client carries it in every frame) keeps the episode's retargeting
        self.demo, self.evicted, self.localized = demo, False, self.localized if same else None
        if demo is not None:
            self._store.acquire(demo.key)

    def mark_evicted(self) -> None:
        self.demo, self.evicted, self.localized = None, True, None  # the store dropped the entry (and its count)

    def reset(self) -> None:
        """Forget the session's demo; back to the server's default demo, if it has one."""
        self.use(self._default)

    def close(self) -> None:
        self.use(None)


class SessionRegistry:
    def __init__(self, max_sessions: int) -> None:
        self.max_sessions = max_sessions
        self.sessions: dict[int, Session] = {}

    def __len__(self) -> int:
        return len(self.sessions)

    @property
    def full(self) -> bool:
        return len(self.sessions) >= self.max_sessions

    def add(self, session: Session) -> None:
        self.sessions[session.id] = session

    def remove(self, session: Session) -> None:
        self.sessions.pop(session.id, None)
        session.close()

    def count(self, transport: str) -> int:
        return sum(1 for s in self.sessions.values() if s.transport == transport)

    def from_address(self, address: str | None) -> int:
        return sum(1 for s in self.sessions.values() if s.address == address)

    def with_demo(self) -> int:
        """Sessions that could send an infer now (the batcher waits for them only)."""
        return sum(1 for s in self.sessions.values() if s.demo is not None)
