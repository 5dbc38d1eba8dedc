"""`ChunkExecutor`: one action per control step from action chunks.

The policy predicts H actions at once; executing them open-loop for `replan_every` steps and then asking again
is how pi0-style policies run (LIBERO evaluation: replan every 5). With `ensemble_decay` set, every chunk that
covers the current step votes (ACT's temporal ensembling): weights exp(-decay * i), i = 0 for the oldest chunk,
so a larger decay trusts older predictions more and decay 0 is a plain average."""

from __future__ import annotations

from typing import Any, Callable

import numpy as np


class ChunkExecutor:
    def __init__(
        self, policy: Callable[[dict], np.ndarray] | Any, replan_every: int = 5, ensemble_decay: float | None = None,
    ) -> None:
        """policy: a callable obs -> float32 [H, Da], or an object with .infer (e.g. a ContextFlowClient)."""
        if replan_every < 1:
            raise ValueError(f"replan_every must be >= 1, got {replan_every}")
        self._infer = policy.infer if hasattr(policy, "infer") else policy
        self.replan_every = replan_every
        self.ensemble_decay = ensemble_decay
        self.reset()

    def reset(self) -> None:
        """Start a new episode: forget every chunk."""
        self.t = 0
        self._chunks: list[tuple[int, np.ndarray]] = []  # (step the chunk starts at, [H, Da]), oldest first

    def step(self, obs: dict[str, Any]) -> np.ndarray:
        """The action [Da] for this control step; queries the policy every `replan_every` steps."""
        if self.t % self.replan_every == 0 or not self._chunks:
            chunk = np.asarray(self._infer(obs), dtype=np.float32)
            if chunk.ndim != 2 or len(chunk) < self.replan_every:
                raise ValueError(f"expected a chunk [H >= {self.replan_every}, action_dim], got shape {chunk.shape}")
            self._chunks.append((self.t, chunk))
        # Keep the chunks that still cover this step (all but the newest only matter when ensembling).
        self._chunks = [(s, c) for s, c in self._chunks if self.t - s < len(c)]
        if self.ensemble_decay is None:
            start, chunk = self._chunks[-1]
            action = chunk[self.t - start]
        else:
            preds = np.stack([c[self.t - s] for s, c in self._chunks])  # [n, Da], oldest first
            weights = np.exp(-self.ensemble_decay * np.arange(len(preds)))
            action = (weights[:, None] * preds).sum(0) / weights.sum()
        self.t += 1
        return action.astype(np.float32)
