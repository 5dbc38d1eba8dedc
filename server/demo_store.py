"""Encoded demos shared by content hash, within a byte budget, least recently used evicted first.

A session holds a hash, not the cache: an identical demo (a reconnect, a second robot with the same task) is
encoded once. Entries no session references are evicted before referenced ones; the pinned default demo never
is. A session whose entry was evicted gets `demo_evicted` on its next infer and its client re-sends the demo; so
does an observation that names an evicted demo by `demo_id` (the store remembers the latest evicted hashes)."""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass
from typing import Any


@dataclass
class _Entry:
    cache: Any  # model DemoCache
    nbytes: int
    refs: int = 0
    pinned: bool = False


class DemoStore:
    REMEMBER_EVICTED = 4096  # hashes (64 chars each) kept to tell "evicted" from "never sent"

    def __init__(self, budget_bytes: int) -> None:
        self.budget_bytes = budget_bytes
        self._entries: OrderedDict[str, _Entry] = OrderedDict()  # oldest use first
        self._evicted: OrderedDict[str, None] = OrderedDict()  # evicted and not stored again, oldest first
        self.nbytes = 0
        self.evictions = 0

    def __contains__(self, key: str) -> bool:
        return key in self._entries

    def __len__(self) -> int:
        return len(self._entries)

    def get(self, key: str) -> Any | None:
        """The cache for `key`, marked as just used; None when it was evicted (or never stored)."""
        entry = self._entries.get(key)
        if entry is None:
            return None
        self._entries.move_to_end(key)
        return entry.cache

    def was_evicted(self, key: str) -> bool:
        """Whether `key` was stored here and evicted since (as far as the last REMEMBER_EVICTED evictions go)."""
        return key in self._evicted

    def fits(self, nbytes: int) -> bool:
        """Whether an entry of this size could ever be stored next to the pinned ones."""
        pinned = sum(e.nbytes for e in self._entries.values() if e.pinned)
        return pinned + nbytes <= self.budget_bytes

    def put(self, key: str, cache: Any, nbytes: int, pinned: bool = False) -> list[str]:
        """Store an encoding (the caller checked `fits`); returns the keys evicted to make room."""
        if key in self._entries:
            self.get(key)
            return []
        evicted = self._make_room(nbytes)
        self._evicted.pop(key, None)
        self._entries[key] = _Entry(cache, nbytes, pinned=pinned)
        self.nbytes += nbytes
        return evicted

    def acquire(self, key: str) -> None:
        if key in self._entries:
            self._entries[key].refs += 1

    def release(self, key: str) -> None:
        # An unreferenced entry stays (a reconnect reuses it) until the budget needs its room.
        if key in self._entries:
            self._entries[key].refs = max(0, self._entries[key].refs - 1)

    def _make_room(self, nbytes: int) -> list[str]:
        movable = [(e.refs > 0, k) for k, e in self._entries.items() if not e.pinned]
        order = [k for _, k in sorted(movable, key=lambda rk: rk[0])]  # stable: unreferenced first, each by age
        evicted: list[str] = []
        for key in order:
            if self.nbytes + nbytes <= self.budget_bytes:
                break
            self.nbytes -= self._entries.pop(key).nbytes
            evicted.append(key)
            self._evicted[key] = None
            if len(self._evicted) > self.REMEMBER_EVICTED:
                self._evicted.popitem(last=False)
        self.evictions += len(evicted)
        return evicted
