"""Encoded demos in fixed-size slots of a few large allocations, so --cache-bytes is real memory.

A DemoCache holds small tensors (block D's KV per layer, the prompt): allocated one by one right after an
encoding's large temporaries, they pin the heap pages around them, and the freed temporaries are never returned to
the system (measured on the tiny preset: ~150 KiB of RSS per cached demo against 8.5 KiB of tensors). Block D has a
fixed token count, so every demo's tensors fit one slot of the same size: the pool copies them into a slot of a
chunk (one allocation of many slots, which the allocator maps on its own) and the cache keeps views. A slot is
freed when the last reference to its cache goes (an evicted entry may still be in a batch being computed).

What the store counts per entry (`entry_bytes`) is the slot plus `TENSOR_OVERHEAD_BYTES` per tensor: the tensor,
storage and dataclass objects around each (~1 KiB each, measured on CPython 3.11 and torch 2.x), which on the tiny
preset are as large as the tensors themselves and on the paper preset negligible."""

from __future__ import annotations

import threading
import weakref
from typing import Any

import torch

TENSOR_OVERHEAD_BYTES = 1024
_ALIGN = 64
_CHUNK_BYTES = 8 * 2**20  # slots allocated together: above every allocator's mmap threshold


def _packed(t: torch.Tensor) -> int:
    return -(-t.numel() * t.element_size() // _ALIGN) * _ALIGN


class DemoPool:
    def __init__(self, budget_bytes: int) -> None:
        self.budget_bytes = budget_bytes
        self.slot_bytes = 0  # set by the first demo (every demo of a model has the same tensor shapes)
        self._chunks: list[torch.Tensor] = []
        self._free: list[tuple[int, int]] = []  # (chunk, slot)
        self._lock = threading.Lock()  # slots are freed by the garbage collector, on whatever thread

    @property
    def allocated_bytes(self) -> int:
        return sum(c.numel() for c in self._chunks)

    def entry_bytes(self, cache: Any) -> int:
        """What an entry costs: its slot (or its tensors, unpooled) and the objects around its tensors."""
        tensors = cache.tensors()
        return (self.slot_bytes or sum(map(_packed, tensors))) + TENSOR_OVERHEAD_BYTES * len(tensors)

    def adopt(self, cache: Any) -> Any:
        """The same cache with its tensors copied into a slot (model worker thread: it may copy on the device)."""
        tensors = cache.tensors()
        need = sum(map(_packed, tensors))
        if not self.slot_bytes:
            self.slot_bytes = need
        if need > self.slot_bytes:  # not the model's fixed shapes: keep it as it is
            return cache
        with self._lock:
            if not self._free:
                self._grow(cache.device)
            chunk, slot = self._free.pop()
        base = self._chunks[chunk][slot * self.slot_bytes:(slot + 1) * self.slot_bytes]
        offset = 0

        def place(t: torch.Tensor) -> torch.Tensor:
            nonlocal offset
            n = t.numel() * t.element_size()
            view = base[offset:offset + n].view(t.dtype).view(t.shape)
            view.copy_(t)
            offset += _packed(t)
            return view

        pooled = cache.map_tensors(place)
        weakref.finalize(pooled, self._release, chunk, slot)
        return pooled

    def _grow(self, device: torch.device) -> None:
        slots = max(1, _CHUNK_BYTES // self.slot_bytes)
        self._chunks.append(torch.empty(slots * self.slot_bytes, dtype=torch.uint8, device=device))
        self._free.extend((len(self._chunks) - 1, s) for s in reversed(range(slots)))

    def _release(self, chunk: int, slot: int) -> None:
        with self._lock:
            self._free.append((chunk, slot))
