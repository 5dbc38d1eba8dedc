"""The one interface every robot module implements (robots/libero.py, robots/aloha.py): what the robot's state and
action dims mean, its cameras, its control rate, its gripper convention, and where its hands are for a state.

Nothing here imports torch; a robot's kinematics import MuJoCo (and mink for IK) only when they are first used.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .layout import Layout


@dataclass(frozen=True)
class Robot:
    """One robot. `layout` is what a checkpoint stores of it (config.json "robot"); the rest describes it to
    drivers, datasets and people.

    dataset_names: the LeRobot info.json `robot_type` values that mean this robot (a collector writes the first);
    cameras: protocol camera name -> the simulator's camera of the same view;
    gripper: the gripper convention, in words (what its state and command values mean).
    """

    name: str
    dataset_names: tuple[str, ...]
    state_names: tuple[str, ...]
    action_names: tuple[str, ...]
    cameras: dict[str, str]
    control_hz: float
    gripper: str
    layout: Layout = field(repr=False)

    def __post_init__(self) -> None:
        for what, names, dim in (("state_names", self.state_names, self.layout.state_dim),
                                 ("action_names", self.action_names, self.layout.action_dim)):
            if len(names) != dim:
                raise ValueError(f"robot {self.name!r} {what}: expected {dim} names, got {len(names)}")

    @property
    def state_dim(self) -> int:
        return self.layout.state_dim

    @property
    def action_dim(self) -> int:
        return self.layout.action_dim

    @property
    def dataset_name(self) -> str:
        """The `robot_type` a collector writes into a dataset's info.json."""
        return self.dataset_names[0]

    def check_dims(self, field: str, state_dim: int, action_dim: int) -> None:
        """ValueError naming `field`, this robot and the dims it has, unless the vectors have this robot's dims."""
        if (int(state_dim), int(action_dim)) != (self.state_dim, self.action_dim):
            raise ValueError(f"{field}: robot {self.name!r} has state_dim {self.state_dim} and action_dim "
                             f"{self.action_dim}; got state_dim {state_dim} and action_dim {action_dim}")

    def kinematics(self):  # noqa: ANN201 - the robot module's Kinematics
        """A new kinematics object (forward and inverse) for the calling thread: joint-space robots have one."""
        raise NotImplementedError(f"robot {self.name!r} has no kinematics here: its state already holds its hand")

    def hand_poses(self, state: np.ndarray) -> np.ndarray:
        """[..., arms, 4, 4] float64: each arm's gripper frame in the robot frame (metres) for states [..., state_dim],
        arms in the layout's order (one for a single-arm robot)."""
        raise NotImplementedError
