"""A joint-space demo moved to where its objects are now (ALOHA): the arm that grasps is found from the demo's
gripper commands, its gripper path (forward kinematics of each action's joint targets) is shifted row by row by
retarget/segments.py's schedule (approach and grasp with the object, carry and place with the destination), turned
about the demo's grasp point where the object turned (as much of the turn as the row takes of the object's move),
and turned back into joint targets by inverse kinematics, each row seeded with the demo's own joints there. Another
arm that moves goes with what it works on (`_shifts`); one that holds still, and both grippers, keep the demo's
commands.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np

from ..robots import JointLayout, get_robot
from .segments import object_weight, phase_rows, shift_schedule


@dataclass(frozen=True)
class MovedJoints:
    actions: np.ndarray  # [T, action_dim] the demo's joint targets, the moving arm's moved
    arm: str | None  # the arm that grasps (None: the demo never closes a gripper; nothing moved)
    shift: np.ndarray  # [T, 3] how far each row of the grasping arm's gripper target moved (metres)
    ik_error_m: float  # the largest distance of a moved gripper frame from its target
    ik_error_deg: float
    states: np.ndarray | None = None  # [T, D] the demo's states moved alike, when given
    moved_arms: tuple[str, ...] = ()  # every arm that moved: the grasping one first


# A path moved out of the arm's reach (another hand's demo moved to the far side of the table) made every row's IK run
# its full 2 x 200 iterations: 30 s and more at an episode's start, where a reachable path takes 0.5 s. After the
# first row that misses by more than REACH_M the others get OUT_OF_REACH_ITERS: as near as a few steps get (such a
# path is wrong either way; MovedJoints.ik_error_m says how far), and a path every row of which is reached is unchanged.
REACH_M = 0.01
OUT_OF_REACH_ITERS = 10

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


MOVES_M = 0.02  # an arm whose gripper frame never gets this far from where it starts holds still: it stays


def _shifts(actions: np.ndarray, frames: np.ndarray, layout: JointLayout, primary: str, d_obj: np.ndarray,
            d_dest: np.ndarray) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray], np.ndarray]:
    """{arm: [T, 3] shift of its gripper target per row}: the grasping arm's by the pick-and-place schedule (one that
    never lets go, by the object's move throughout); every other
    arm that moves, whole (ramped in before it acts), by what it works on: where it takes hold of something the
    grasping arm holds, as the grasping arm moved there (uncap: the cap hand, with the pen; transfer-cube: the left
    hand takes the cube where the right one carries it); else the object or the destination, whichever is nearer
    where it acts (closes its gripper; one that never does: where it gets lowest; put-in-box: the lid hand presses
    the lid of the box). Also {arm: [T] how much of the object's turn each row takes} (what goes with the object
    turns with it: object_weight) and the pivot, the demo's grasp point [3]."""
    n, names = len(actions), [a.name for a in layout.arms]
    p = names.index(primary)
    shut = gripping(actions, layout, layout.arm(primary))
    close = int(np.flatnonzero(shut)[0])
    opened = np.flatnonzero(~shut[close:])
    grasp = frames[close, p, :2, 3]
    release = frames[close + int(opened[0]), p, :2, 3] if len(opened) else None  # None: it holds on to the end
    # An arm that holds on to the end puts nothing down: its object stays in the hand, so the whole path goes with
    # the object. Ramping it toward the "destination" (what the localizer reads under the demo's last pose: for
    # uncap a patch along the pen, found 3.5 cm off along it on layout 103) drew the pen hand toward the cap hand
    # mid-pull and left the cap on (tuning split, layouts 100-104, seed 5: 3 of the 4 served failures)
    carry = d_dest if release is not None else d_obj
    phases = phase_rows(frames[:, p, 2, 3], shut, n)
    out = {primary: shift_schedule(n, phases, d_obj, carry)}
    turns = {primary: object_weight(n, phases, carried=release is None)}
    for a, arm in enumerate(layout.arms):
        pos = frames[:, a, :3, 3]
        if arm.name == primary or np.linalg.norm(pos - pos[0], axis=1).max() < MOVES_M:
            continue
        grips = gripping(actions, layout, arm)
        # where it acts: where it closes on something, or (it pushes or presses) where it gets lowest
        own = grips if grips.any() else np.arange(n) >= int(np.argmin(pos[:, 2]))
        acts = int(np.flatnonzero(own)[0])
        if grips.any() and shut[acts]:
            d = out[primary][acts]  # it takes hold of what the grasping arm holds: it goes with it
            with_object = turns[primary][acts]
        else:
            near_object = release is None or (np.linalg.norm(pos[acts, :2] - grasp)
                                               <= np.linalg.norm(pos[acts, :2] - release))
            d, with_object = (d_obj, 1.0) if near_object else (d_dest, 0.0)
        own_phases = phase_rows(pos[:, 2], own, n)
        out[arm.name] = shift_schedule(n, own_phases, d, d)
        turns[arm.name] = with_object * object_weight(n, own_phases, carried=True)
    return out, turns, frames[close, p, :3, 3]


def _turn(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def retarget_joints(actions: np.ndarray, layout: JointLayout, kinematics, d_obj: np.ndarray,
                    d_dest: np.ndarray, states: np.ndarray | None = None, yaw: float = 0.0) -> MovedJoints:
    """`actions` [T, D] (absolute joint targets of a robot of `layout`) moved by how far the demo's object (d_obj) and
    destination (d_dest, metres [3], world frame) moved; `kinematics`: the robot's (robots/aloha.py Kinematics).
    `yaw` (radians about +z): how far the object turned; what goes with it (its approach and grasp, and what is
    done to it in the hand) turns with it about the demo's grasp point, the gripper frames' orientations included.
    With `states` [T, D] (the demo's joint states at the same rows: a prior's path aligns on them) those move too:
    by the same joint change as that row's action (the state trails its target by a step or two; one IK a row)."""
    actions = np.asarray(actions, np.float64)
    name = grasping_arm(actions, layout)
    moved_states = None if states is None else np.asarray(states, np.float64).copy()
    if name is None:
        return MovedJoints(actions.copy(), None, np.zeros((len(actions), 3)), 0.0, 0.0, moved_states)
    frames = kinematics.fk(actions)  # [T, arms, 4, 4] where each row commands the gripper frames
    shifts, turns, pivot = _shifts(actions, frames, layout, name, d_obj, d_dest)
    out = actions.copy()
    pos_err, rot_err = 0.0, 0.0
    for a, arm in enumerate(layout.arms):
        if arm.name not in shifts:
            continue
        shift, joints = shifts[arm.name], list(arm.joints)
        change = np.zeros(len(joints))  # the last moved row's joint change: the next row's moves nearly as much
        reached = True  # once a row is out of the arm's reach, the rest get OUT_OF_REACH_ITERS steps each
        angle = yaw * turns[arm.name]
        for t in range(len(actions)):
            if not np.any(shift[t]) and not angle[t]:
                continue  # unmoved rows keep the demo's joints exactly
            goal = frames[t, a].copy()
            goal[:3, 3] += shift[t]
            if angle[t]:  # turned about the grasp point, as moved
                r = _turn(float(angle[t]))
                goal[:3, 3] += (r - np.eye(3)) @ (frames[t, a, :3, 3] - pivot)
                goal[:3, :3] = r @ goal[:3, :3]
            seed = out[t].copy()
            seed[joints] += change  # the demo's own row (its branch) moved as the last one was: a few IK steps away
            found = kinematics.ik(goal[None], seed, arms=(arm.name,),
                                  **({} if reached else {"max_iters": OUT_OF_REACH_ITERS}))
            reached = reached and float(found.position_error_m.max()) <= REACH_M
            out[t, joints] = found.state[joints]
            change = out[t, joints] - actions[t, joints]
            pos_err = max(pos_err, float(found.position_error_m.max()))
            rot_err = max(rot_err, float(found.rotation_error_deg.max()))
        if moved_states is not None:
            moved_states[:, joints] += out[:, joints] - actions[:, joints]
    return MovedJoints(out, name, shifts[name].astype(np.float64), pos_err, rot_err, moved_states,
                       tuple(shifts))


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
