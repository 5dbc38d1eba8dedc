"""Normalization stats: the one home of z-scoring for demo states/actions, the robot's state and training targets.

x_norm = (x - mean) / (std + 1e-6), per dimension in robot units; then zero-padded to `pad_dim`. The demo's
states and actions use the same stats as the robot's (so the demo speaks the model's units). Saved next to the
weights as norm_stats.json.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import torch

EPS = 1e-6


@dataclass
class NormStats:
    state_mean: np.ndarray  # f32 [Ds]
    state_std: np.ndarray  # f32 [Ds]
    action_mean: np.ndarray  # f32 [Da]
    action_std: np.ndarray  # f32 [Da]

    def __post_init__(self) -> None:
        for name in ("state_mean", "state_std", "action_mean", "action_std"):
            arr = np.asarray(getattr(self, name), dtype=np.float32).reshape(-1)
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"norm stats: {name} has non-finite values")
            setattr(self, name, arr)
        if self.state_mean.shape != self.state_std.shape or self.action_mean.shape != self.action_std.shape:
            raise ValueError("norm stats: mean and std shapes differ")
        if (self.state_std < 0).any() or (self.action_std < 0).any():
            raise ValueError("norm stats: std must be >= 0")

    @classmethod
    def identity(cls, state_dim: int, action_dim: int) -> "NormStats":
        return cls(np.zeros(state_dim), np.ones(state_dim), np.zeros(action_dim), np.ones(action_dim))

    @classmethod
    def from_data(cls, states: np.ndarray, actions: np.ndarray) -> "NormStats":
        """Stats from rows of robot states [N, Ds] and actions [N, Da] (what training computes)."""
        s, a = np.asarray(states, np.float64), np.asarray(actions, np.float64)
        return cls(s.mean(0), s.std(0), a.mean(0), a.std(0))

    @property
    def state_dim(self) -> int:
        return self.state_mean.shape[0]

    @property
    def action_dim(self) -> int:
        return self.action_mean.shape[0]

    def normalize_state(self, x: np.ndarray) -> np.ndarray:
        return ((np.asarray(x, np.float32) - self.state_mean) / (self.state_std + EPS)).astype(np.float32)

    def normalize_actions(self, x: np.ndarray) -> np.ndarray:
        return ((np.asarray(x, np.float32) - self.action_mean) / (self.action_std + EPS)).astype(np.float32)

    def unnormalize_actions(self, x: np.ndarray) -> np.ndarray:
        """x: [..., >= Da] normalized (possibly padded) -> [..., Da] robot units."""
        x = np.asarray(x, np.float32)[..., : self.action_dim]
        return (x * (self.action_std + EPS) + self.action_mean).astype(np.float32)

    def unnormalize_dims(self, x: torch.Tensor, kind: str, dims: list[int] | int) -> torch.Tensor:
        """Normalized model rows x[..., dims] (a tensor, on any device) -> those dims in robot units (float32);
        kind "state" or "actions". For the model's own geometry (model/prior.py, model/retarget.py)."""
        import torch

        mean = self.state_mean if kind == "state" else self.action_mean
        m = torch.as_tensor(mean[dims], dtype=torch.float32, device=x.device)
        return x[..., dims].float() * self.scale_dims(kind, dims, x.device) + m

    def scale_dims(self, kind: str, dims: list[int] | int, device=None) -> "torch.Tensor":
        """What one normalized unit of those dims is in robot units (std + EPS), a float32 tensor: for moving
        normalized rows by a robot-unit delta (model/prior.py)."""
        import torch

        std = self.state_std if kind == "state" else self.action_std
        return torch.as_tensor(std[dims], dtype=torch.float32, device=device) + EPS

    def to_dict(self) -> dict[str, list[float]]:
        return {k: getattr(self, k).tolist() for k in ("state_mean", "state_std", "action_mean", "action_std")}

    @classmethod
    def from_dict(cls, d: dict) -> "NormStats":
        missing = [k for k in ("state_mean", "state_std", "action_mean", "action_std") if k not in d]
        if missing:
            raise ValueError(f"norm stats: missing keys {missing}")
        return cls(d["state_mean"], d["state_std"], d["action_mean"], d["action_std"])

    def save(self, path: str) -> None:
        with open(path, "w") as f:
            json.dump(self.to_dict(), f, indent=1)

    @classmethod
    def load(cls, path: str) -> "NormStats":
        with open(path) as f:
            return cls.from_dict(json.load(f))


def pad_to(x: np.ndarray, width: int) -> np.ndarray:
    """Zero-pad the last dim to `width`."""
    x = np.asarray(x, np.float32)
    if x.shape[-1] > width:
        raise ValueError(f"cannot pad dim {x.shape[-1]} to {width}")
    return np.pad(x, [(0, 0)] * (x.ndim - 1) + [(0, width - x.shape[-1])])
