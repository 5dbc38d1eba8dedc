"""Normalization stats over the training split: z-score of states and actions (model/normalize.py's NormStats,
the one home of normalization; the model applies the same stats to the demo's states and actions)."""

from __future__ import annotations

import numpy as np

from ..datasets import EpisodeStore
from ..model import NormStats


def compute_norm_stats(store: EpisodeStore, episodes: list[int]) -> NormStats:
    """Mean and std per dimension over every frame of `episodes` (robot units)."""
    if not episodes:
        raise ValueError("normalization stats: no training episodes (is every task held out by the split?)")
    states, actions = zip(*(store.low_dim(i) for i in episodes))
    return NormStats.from_data(np.concatenate(states), np.concatenate(actions))
