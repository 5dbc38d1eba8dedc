"""Learning rate: linear warmup to the peak, then cosine decay to the floor at the last step (a pure function of
the step, so resuming needs no scheduler state)."""

from __future__ import annotations

import math


def cosine_lr(step: int, peak: float, floor: float, warmup: int, total: int) -> float:
    """lr for optimizer step `step` (0-based)."""
    if warmup > 0 and step < warmup:
        return peak * (step + 1) / warmup
    span = max(1, total - warmup)
    progress = min(1.0, max(0.0, (step - warmup) / span))
    return floor + (peak - floor) * 0.5 * (1.0 + math.cos(math.pi * progress))
