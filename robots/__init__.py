"""Robots: one module per robot, the only place that says what a robot's state and action dims mean, its cameras,
its control rate, its gripper convention and its kinematics (robots/libero.py: LIBERO's Panda, robots/aloha.py:
ALOHA's two ViperX arms). Torch-free; importable beside protocol/ on a robot's computer."""

from __future__ import annotations

from .base import Robot
from .layout import Arm, JointLayout, Layout, RobotLayout, layout_from_dict
from . import aloha, libero

ROBOTS: dict[str, Robot] = {r.name: r for r in (libero.ROBOT, aloha.ROBOT)}

__all__ = ["ROBOTS", "Arm", "JointLayout", "Layout", "Robot", "RobotLayout", "get_robot", "layout_from_dict",
           "legacy_layout", "robot_of_dataset"]


def get_robot(name: str) -> Robot:
    """The robot called `name` (a ROBOTS key or a dataset's robot_type, e.g. "panda"); ValueError names the choices."""
    for robot in ROBOTS.values():
        if name == robot.name or name in robot.dataset_names:
            return robot
    known = sorted({n for r in ROBOTS.values() for n in (r.name, *r.dataset_names)})
    raise ValueError(f"robot: unknown robot {name!r}; expected one of {known}")


def robot_of_dataset(robot_type: str | None, state_dim: int, action_dim: int) -> Robot | None:
    """The robot a dataset's info.json `robot_type` names, its dims checked (ValueError naming `robot_type`, the robot
    and the dims it has); None for a dataset that names no robot or one this project does not describe."""
    if robot_type is None:
        return None
    try:
        robot = get_robot(robot_type)
    except ValueError:
        return None  # another lab's robot: its data trains plain models, as before robots were described
    robot.check_dims(f"dataset robot_type {robot_type!r}", state_dim, action_dim)
    return robot


def legacy_layout(state_dim: int, action_dim: int) -> Layout | None:
    """The layout of a checkpoint written before layouts were stored: all were trained on LIBERO, so LIBERO's where
    its dims are LIBERO's, else none."""
    lib = libero.LAYOUT
    return lib if (state_dim, action_dim) == (lib.state_dim, lib.action_dim) else None
