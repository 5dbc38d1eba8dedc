"""A joint-space demo moved to where its objects are now (ALOHA): the arm that grasps is found from the demo's
gripper commands, its gripper path (forward kinematics of each action's joint targets) is shifted row by row by
retarget/segments.py's schedule (approach and grasp with the object, carry and place with the destination), and
turned back into joint targets by inverse kinematics, each row seeded with the demo's own joints there. The other arm and both
grippers keep the demo's commands.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np

from ..robots import JointLayout, get_robot
from .segments import phase_rows, shift_schedule


@dataclass(frozen=True)
class MovedJoints:
    actions: np.ndarray  # [T, action_dim] the demo's joint targets, the moving arm's moved
    arm: str | None  # the arm that grasps (None: the demo never closes a gripper; nothing moved)
    shift: np.ndarray  # [T, 3] how far each row's gripper target moved (metres)
    ik_error_m: float  # the largest distance of a moved gripper frame from its target
    ik_error_deg: float
    states: np.ndarray | None = None  # [T, D] the demo's states moved alike, when given


_LOCAL = threading.local()


def kinematics_of(robot: str):  # noqa: ANN201 - the robot's Kinematics
    """The kinematics of the robot named `robot` for the calling thread (built once per thread: a MuJoCo model and
    IK state, not thread-safe)."""
    cache = _LOCAL.__dict__.setdefault("kinematics", {})
    if robot not in cache:
        cache[robot] = get_robot(robot).kinematics()
    return cache[robot]


def gripping(actions: np.ndarray, layout: JointLayout, arm) -> np.ndarray:  # noqa: ANN001 - an Arm
    """[T] bool: where the demo commands `arm`'s gripper closed on something: closed after it was first opened
    (ALOHA's grippers rest closed until the arm sets out)."""
    shut = np.asarray(layout.closed(np.asarray(actions)[:, arm.gripper]), bool)
    opened = np.cumsum(~shut) > 0
    return shut & opened


def grasping_arm(actions: np.ndarray, layout: JointLayout) -> str | None:
    """The arm whose gripper the demo closes on something first; None when it never does."""
    first = {}
    for arm in layout.arms:
        shut = np.flatnonzero(gripping(actions, layout, arm))
        if len(shut):
            first[arm.name] = int(shut[0])
    return min(first, key=first.get) if first else None


def retarget_joints(actions: np.ndarray, layout: JointLayout, kinematics, d_obj: np.ndarray,
                    d_dest: np.ndarray, states: np.ndarray | None = None) -> MovedJoints:
    """`actions` [T, D] (absolute joint targets of a robot of `layout`) moved by how far the demo's object (d_obj) and
    destination (d_dest, metres [3], world frame) moved; `kinematics`: the robot's (robots/aloha.py Kinematics).
    With `states` [T, D] (the demo's joint states at the same rows: a prior's path aligns on them) those move too:
    by the same joint change as that row's action (the state trails its target by a step or two; one IK a row)."""
    actions = np.asarray(actions, np.float64)
    name = grasping_arm(actions, layout)
    if name is None:
        return MovedJoints(actions.copy(), None, np.zeros((len(actions), 3)), 0.0, 0.0,
                           None if states is None else np.asarray(states, np.float64).copy())
    arm = layout.arm(name)
    a = [x.name for x in layout.arms].index(name)
    targets = kinematics.fk(actions)[:, a]  # [T, 4, 4] where each row commands the gripper frame
    shut = gripping(actions, layout, arm)
    shift = shift_schedule(len(actions), phase_rows(targets[:, 2, 3], shut, len(actions)), d_obj, d_dest)
    out = actions.copy()
    pos_err, rot_err = 0.0, 0.0
    joints = list(arm.joints)
    change = np.zeros(len(joints))  # the last moved row's joint change: the next row's moves nearly as much
    for t in range(len(actions)):
        if not np.any(shift[t]):
            continue  # unmoved rows keep the demo's joints exactly
        goal = targets[t].copy()
        goal[:3, 3] += shift[t]
        seed = actions[t].copy()
        seed[joints] += change  # the demo's own row (its branch) moved as the last one was: a few IK steps away
        found = kinematics.ik(goal[None], seed, arms=(name,))
        out[t, joints] = found.state[joints]
        change = out[t, joints] - actions[t, joints]
        pos_err, rot_err = max(pos_err, float(found.position_error_m.max())), max(rot_err,
                                                                                 float(found.rotation_error_deg.max()))
    moved_states = None
    if states is not None:
        moved_states = np.asarray(states, np.float64).copy()
        moved_states[:, joints] += out[:, joints] - actions[:, joints]
    return MovedJoints(out, name, shift.astype(np.float64), pos_err, rot_err, moved_states)


def grasp_points(actions: np.ndarray, layout: JointLayout, kinematics) -> tuple[np.ndarray, np.ndarray] | None:
    """(grasp point, release point) [3] each, world frame: the grasping arm's commanded gripper frame where the demo
    closes it on something and where it next opens (the demo's end if never); None when no gripper closes. What the
    localizer looks for in the demo's first frame (retarget/localize.py DemoView)."""
    actions = np.asarray(actions, np.float64)
    name = grasping_arm(actions, layout)
    if name is None:
        return None
    arm = layout.arm(name)
    shut = gripping(actions, layout, arm)
    close = int(np.flatnonzero(shut)[0])
    opened = np.flatnonzero(~shut[close:])
    release = close + int(opened[0]) if len(opened) else len(actions) - 1
    a = [x.name for x in layout.arms].index(name)
    frames = kinematics.fk(actions[[close, release]])[:, a]
    return frames[0, :3, 3], frames[1, :3, 3]
