"""The demo's path moved to where the objects are now (model/retarget.py), and the prior's alignment moving on
through a demo's dwell (model/prior.py align, dwell_m)."""

from __future__ import annotations

import numpy as np
import torch

from contextflow.model.normalize import NormStats
from contextflow.robots.libero import LAYOUT as LIBERO
from contextflow.model.prior import align, demo_path
from contextflow.model.retarget import retarget
from contextflow.retarget.segments import phase_rows


def pick_place_demo(n: int = 100) -> tuple[np.ndarray, np.ndarray]:
    """Hover, descend to z 0.1 with open fingers, close (rows 40-49 wait), lift to 0.3, carry along y, descend to
    z 0.2 and open at row 90: LIBERO state (xyz, axis-angle, fingers) and actions (xyz, rotation, gripper)."""
    k = np.arange(n)
    z = np.interp(k, [0, 20, 38, 50, 60, 75, 88, 100], [0.3, 0.3, 0.1, 0.1, 0.3, 0.3, 0.2, 0.2])
    y = np.interp(k, [0, 60, 75, 100], [0.0, 0.0, 0.3, 0.3])
    state = np.zeros((n, 8), np.float32)
    state[:, 1], state[:, 2] = y, z
    state[:, 6] = np.where((k >= 40) & (k < 90), 0.01, 0.04)
    state[:, 7] = -state[:, 6]
    actions = np.zeros((n, 7), np.float32)
    actions[:, -1] = np.where((k >= 40) & (k < 90), 1.0, -1.0)
    return state, actions


def path_of(state: np.ndarray, actions: np.ndarray) -> tuple[torch.Tensor, NormStats]:
    stats = NormStats.identity(8, 7)
    s, a = torch.from_numpy(state)[None], torch.from_numpy(actions)[None]
    ones = lambda x: torch.ones(x.shape[:2], dtype=torch.bool)  # noqa: E731
    return demo_path(s, ones(s), a, ones(a), stats, LIBERO), stats


def test_phases_come_from_the_gripper_and_the_hands_height():
    state, actions = pick_place_demo()
    path, _ = path_of(state, actions)
    descent, close, lift, place = phase_rows(path[0, :, 2].numpy(), (path[0, :, 8 + 6] > 0).numpy(), 100)
    assert close == 40
    assert 20 <= descent < 30  # where the hand leaves its hover height
    assert 50 < lift < 60  # back up (most of the way) after the grasp
    assert 75 <= place < 88  # the carry's end, before the place descent


def test_grasp_rows_move_with_the_object_and_place_rows_with_the_destination():
    state, actions = pick_place_demo()
    path, stats = path_of(state, actions)
    d_obj, d_dest = torch.tensor([[0.1, -0.05, 0.0]]), torch.tensor([[0.0, 0.08, 0.0]])
    out = retarget(path, d_obj, d_dest, stats, LIBERO)
    shift = (out - path)[0, :, :3].numpy()
    np.testing.assert_allclose(shift[0], 0.0, atol=1e-7)  # the start stays where the robot is
    for row in (30, 40, 45, 52):  # descent, close, wait, lift: with the object
        np.testing.assert_allclose(shift[row], d_obj[0], atol=1e-6)
    for row in (90, 99):  # the place and the release: with the destination
        np.testing.assert_allclose(shift[row], d_dest[0], atol=1e-6)
    # the ramps' per-row steps are added to the hand's actions, in OSC units of LIBERO.step_m a step
    step = (out - path)[0, :, 8:11].numpy()
    np.testing.assert_allclose(step[:-1] * LIBERO.step_m, np.diff(shift, axis=0), atol=1e-6)
    np.testing.assert_array_equal((out - path)[0, :, 11:], 0.0)  # rotation and gripper untouched


def test_a_demo_that_never_closes_the_gripper_moves_whole_after_the_ramp():
    state, actions = pick_place_demo()
    actions[:, -1] = -1.0
    path, stats = path_of(state, actions)
    out = retarget(path, torch.tensor([[0.05, 0.0, 0.0]]), torch.zeros(1, 3), stats, LIBERO)
    np.testing.assert_allclose((out - path)[0, -1, :3].numpy(), [0.05, 0.0, 0.0], atol=1e-6)


def test_align_moves_on_through_a_dwell_only_when_asked():
    state, actions = pick_place_demo()
    path, _ = path_of(state, actions)
    rows = path[..., :8]
    now = torch.from_numpy(state[44])[None] + torch.tensor([[0.0, 0.0, 0.0005, 0, 0, 0, 0, 0]])
    assert int(align(rows, now)) == 40  # every waiting row fits as well: the first is the nearest
    j = int(align(rows, now, dwell_m=0.005))
    assert 48 <= j <= 50  # the end of the wait, not the lift's top
    moving = torch.from_numpy(state[30])[None]
    assert int(align(rows, moving, dwell_m=0.005)) in (30, 31)  # a moving stretch is not skipped


def test_align_with_a_dwell_never_answers_a_row_before_the_first():
    state, actions = pick_place_demo()
    path, _ = path_of(state, actions)
    lost = torch.full((1, 8), float("nan"))  # a state nothing is near (a NaN estimate upstream)
    # nothing is near, so nothing is a dwell to move on through: the nearest (the first of all-NaN ties) is kept
    assert int(align(path[..., :8], lost, dwell_m=0.005)) == 0
