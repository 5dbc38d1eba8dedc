"""Demo subsampling (paper Sec. 3.2: N1 frames, N2 states, N3 actions), defined once for client, server and training.

Indices are uniform over the episode and include its first and last step. A shorter episode is repeat-padded:
frames repeat (linspace over fewer positions), states and actions take every step and repeat the last one.
Subsampling a demo that is already subsampled with the same spec changes nothing, so a client may do it before
sending and the server may do it again safely.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class DemoSpec:
    frames: int = 8
    states: int = 128
    actions: int = 128

    def to_dict(self) -> dict[str, int]:
        return {"frames": self.frames, "states": self.states, "actions": self.actions}

    @classmethod
    def from_dict(cls, d: dict) -> "DemoSpec":
        return cls(frames=int(d["frames"]), states=int(d["states"]), actions=int(d["actions"]))


def frame_indices(length: int, n: int) -> np.ndarray:
    """n indices spread uniformly over [0, length-1], first and last included; repeats when length < n."""
    if length < 1 or n < 1:
        raise ValueError(f"need length >= 1 and n >= 1, got length={length}, n={n}")
    return np.linspace(0, length - 1, n).astype(np.int64)


def sequence_indices(length: int, n: int) -> np.ndarray:
    """Like frame_indices, but a sequence shorter than n keeps every step and repeats its last one to n."""
    if length < 1 or n < 1:
        raise ValueError(f"need length >= 1 and n >= 1, got length={length}, n={n}")
    idx = np.linspace(0, length - 1, min(n, length)).astype(np.int64)
    return np.concatenate([idx, np.full(n - len(idx), length - 1, dtype=np.int64)])


def subsample_episode(episode: "Episode", spec: DemoSpec = DemoSpec()) -> "Episode":
    """The demo the model sees: spec.frames images per camera, spec.states states, spec.actions actions."""
    from .episode import Episode

    fidx = frame_indices(episode.num_frames, spec.frames)
    return Episode(
        images={cam: np.ascontiguousarray(frames[fidx]) for cam, frames in episode.images.items()},
        state=np.ascontiguousarray(episode.state[sequence_indices(len(episode.state), spec.states)]),
        actions=np.ascontiguousarray(episode.actions[sequence_indices(len(episode.actions), spec.actions)]),
        prompt=episode.prompt,
        calibration=episode.calibration,
    )
