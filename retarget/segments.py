"""The phases of a pick-and-place demo and how far each of its rows moves when the object and the destination moved
(numpy; model/retarget.py applies it to a hand's path on the model's tensors, retarget/joints.py to an arm's
gripper path through its kinematics):

    rows:   start ... descent | grasp, close, lift | carry ... | place descent, release ... end
    shift:  0 -> d_obj (ramp) |       d_obj        | d_obj -> d_dest (ramp) |      d_dest

The phases come from the demo itself: the first gripper close and the next open, and the hand's height around
them (a descent starts where the hand leaves its hover height, a lift ends where it is back up: DESCENT_FRACTION of
the way).
"""

from __future__ import annotations

import numpy as np

DESCENT_FRACTION = 0.6  # of the height between hover and grasp (or carry and place): where a descent starts


def phase_rows(z: np.ndarray, shut: np.ndarray, n: int) -> tuple[int, int, int, int]:
    """One demo's (descent start, first close, lift end, place-descent start) rows: z [>= n] the hand's height, shut
    [>= n] where the gripper is commanded closed, n the demo's rows. A demo that never closes is all approach: the
    shift ramps in over the whole demo."""
    z, shut = np.asarray(z), np.asarray(shut, bool)  # z keeps its dtype: thresholds compare in it (float32 paths)
    closed = np.flatnonzero(shut[:n])
    if len(closed) == 0:
        return n - 1, n, n, n
    close = int(closed[0])
    opened = np.flatnonzero(~shut[close:n])
    release = close + int(opened[0]) if len(opened) else n
    hover = float(z[:close + 1].max())
    zc = float(z[close])
    above = np.flatnonzero(z[:close + 1] >= zc + DESCENT_FRACTION * (hover - zc))
    descent = int(above[-1]) if len(above) else 0
    carry = z[close:release]
    top = float(carry.max()) if len(carry) else zc
    up = np.flatnonzero(carry >= zc + DESCENT_FRACTION * (top - zc))
    lift = close + int(up[0]) if len(up) else release
    zr = float(z[min(release, n - 1)])
    high = np.flatnonzero(z[lift:release + 1] >= zr + DESCENT_FRACTION * (top - zr))
    place = lift + int(high[-1]) if len(high) else release
    return descent, close, lift, max(place, lift)


def shift_schedule(n_rows: int, phases: tuple[int, int, int, int], d_obj: np.ndarray,
                   d_dest: np.ndarray) -> np.ndarray:
    """float32 [n_rows, 3]: the shift of every row (see the module docstring)."""
    descent, _, lift, place = phases
    d_obj, d_dest = np.asarray(d_obj, np.float32), np.asarray(d_dest, np.float32)
    k = np.arange(n_rows, dtype=np.float32)[:, None]
    ramp_in = np.clip(k / np.float32(max(descent, 1)), 0, 1)
    blend = np.clip((k - np.float32(lift)) / np.float32(max(place - lift, 1)), 0, 1)
    return np.where(k <= lift, ramp_in * d_obj, d_obj + blend * (d_dest - d_obj)).astype(np.float32)


def object_weight(n_rows: int, phases: tuple[int, int, int, int], carried: bool = False) -> np.ndarray:
    """float64 [n_rows]: how much of the object's move each row takes (shift_schedule's weight of d_obj): ramped in
    over the approach, whole from the grasp through the lift, then handed over to the destination; `carried` (the
    object stays in the hand to the end): whole to the end. What turns with the object turns by this much."""
    descent, _, lift, place = phases
    k = np.arange(n_rows, dtype=np.float64)
    ramp_in = np.clip(k / max(descent, 1), 0, 1)
    if carried:
        return ramp_in
    return np.where(k <= lift, ramp_in, 1 - np.clip((k - lift) / max(place - lift, 1), 0, 1))
