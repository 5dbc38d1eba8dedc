"""`contextflow-eval --calib-noise DEG CM` (sim_clients/calibration.py): the declared calibration is the true camera
turned DEG about an axis through its centre and moved CM, one seeded error per task and camera."""

from __future__ import annotations

import numpy as np
from test_model_localize import camera

from contextflow.sim_clients.calibration import declared, perturbed


def pose(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(centre [3], rotation [3, 3]) of a projection K [R | t] (RQ of its left block: K upper triangular)."""
    m = p[:, :3]
    q, r = np.linalg.qr(np.flipud(m).T)
    rot = np.flipud(q.T)
    k = np.flipud(np.fliplr(r.T))
    signs = np.diag(np.sign(np.diag(k)))
    return -np.linalg.solve(m, p[:, 3]), signs @ rot


def test_the_declared_camera_is_off_by_exactly_the_asked_turn_and_shift():
    p = camera(64).projection
    for deg, cm, seed in ((1, 1, 0), (2, 2, 1), (4, 4, 2), (0, 3, 3), (5, 0, 4)):
        q = perturbed(p, deg, cm, np.random.default_rng(seed))
        (c0, r0), (c1, r1) = pose(p), pose(q)
        assert abs(np.linalg.norm(c1 - c0) * 100 - cm) < 1e-9
        turn = np.degrees(np.arccos(np.clip((np.trace(r0 @ r1.T) - 1) / 2, -1, 1)))
        assert abs(turn - deg) < 1e-6, (deg, turn)
        # the intrinsics are the camera's own
        np.testing.assert_allclose(q[:, :3] @ np.linalg.inv(r1), p[:, :3] @ np.linalg.inv(r0), atol=1e-6)


def test_one_error_per_seed_task_and_camera_and_none_for_zero_noise():
    cal = {"image": camera(64).projection, "side": camera(32).projection}
    assert declared(cal, None, 7, "t") is cal and declared(cal, (0, 0), 7, "t") is cal
    a, b = declared(cal, (2, 2), 7, "milk"), declared(cal, (2, 2), 7, "milk")
    np.testing.assert_array_equal(a["image"], b["image"])  # seeded: the same run gives the same error
    assert not np.allclose(a["image"], declared(cal, (2, 2), 7, "bowl")["image"])
    assert not np.allclose(a["image"], declared(cal, (2, 2), 8, "milk")["image"])
    assert not np.allclose(pose(a["image"])[0] - pose(cal["image"])[0], pose(a["side"])[0] - pose(cal["side"])[0])
