"""The one small interface every simulator driver implements, so LIBERO and ALOHA differ only where the sims do.

A driver owns one scene. The rollout loop (shared by collection and evaluation) is:

    env.reset(episode_index)            # a suite init state / a seeded random layout
    while not env.done():
        obs = env.observation(render=needs_image)   # protocol observation dict (images only when rendered)
        env.step(action)                # one robot action in the robot's units
    env.success()                       # the sim's own success predicate

Experts read privileged sim state through `env` (object poses, joint positions) and return actions.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any

import numpy as np


class SimEnv(ABC):
    """One scene of a simulator, speaking protocol observations (docs/PROTOCOL.md §5.1) and robot-unit actions."""

    cameras: tuple[str, ...]  # protocol camera names, in the model's order
    image_size: tuple[int, int]  # (H, W) the images come out at
    state_dim: int
    action_dim: int
    state_names: tuple[str, ...] | None = None  # per-dim meaning, written into datasets (info.json "names")
    action_names: tuple[str, ...] | None = None
    prompt: str  # the task's language instruction
    max_steps: int

    @abstractmethod
    def reset(self, episode_index: int) -> None:
        """Start an episode from the task's episode_index-th initial configuration (deterministic)."""

    @abstractmethod
    def observation(self, render: bool = True) -> dict[str, Any]:
        """{"images": {cam: uint8 [H, W, 3]}, "state": float32 [state_dim], "prompt": str}; no images if not render."""

    @abstractmethod
    def step(self, action: np.ndarray) -> None:
        """Apply one action [action_dim]."""

    @abstractmethod
    def success(self) -> bool:
        """The simulator's own success check (LIBERO's predicate, gym-aloha's reward == 4)."""

    @abstractmethod
    def done(self) -> bool:
        """Success reached or max_steps spent."""

    def close(self) -> None:
        """Free the renderer and the sim."""

    def size_of(self, camera: str) -> tuple[int, int]:
        """(H, W) the camera's images come out at (a driver may render a fixed camera larger for a localizer)."""
        return tuple(self.image_size)

    def view(self, size: int) -> dict[str, np.ndarray]:
        """{camera: uint8 [size, size, 3]} for people (videos), upright, rendered at `size` rather than scaled up from
        the model's images where the simulator can; this default scales the model's images."""
        from ..protocol import resize_with_pad

        return {cam: resize_with_pad(img, size, size) for cam, img in self.observation(render=True)["images"].items()}

    def calibration(self) -> dict[str, np.ndarray]:
        """{camera: [3, 4]} for the cameras that stay put: the projection of a point in the frame of the state's hand
        position to a pixel of that camera's images at image_size (docs/PROTOCOL.md §5.2); {} when none is known."""
        return {}

    def labels(self) -> dict[str, np.ndarray]:
        """Privileged per-frame labels for training-only supervision (object positions, segmentation); a driver
        that has none says so."""
        raise NotImplementedError(f"{type(self).__name__} records no simulator labels")


class Expert(ABC):
    """A scripted policy that solves a task from privileged sim state.

    An expert may execute a perturbed action to widen the states its episodes visit (DART). It then sets
    `label` to the noise-free action it meant, which collection records as the training target; None means
    the executed action is the label.
    """

    label: np.ndarray | None = None

    @abstractmethod
    def reset(self, env: SimEnv, rng: np.random.Generator) -> None:
        """Plan for the episode that env.reset just started; rng adds per-episode variation."""

    @abstractmethod
    def act(self, env: SimEnv) -> np.ndarray:
        """The next action [action_dim] in the robot's units."""
