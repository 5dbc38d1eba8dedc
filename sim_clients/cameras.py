"""A MuJoCo camera as a calibrated real camera declares it: the [3, 4] projection of a world point (homogeneous) to a
pixel (u right, v down; pixel i spans [i, i + 1)) of its image at a given size (docs/PROTOCOL.md §5.2)."""

from __future__ import annotations

import numpy as np


def pinhole(fovy_deg: float, xpos: np.ndarray, xmat: np.ndarray, size: tuple[int, int],
            mirrored: bool = False) -> np.ndarray:
    """MuJoCo's pinhole (vertical field of view `fovy_deg`, pose xpos [3] and xmat [9] or [3, 3]; it looks along -z
    with y up) for an image of `size` (H, W); `mirrored`: the image is the render flipped left-right (LIBERO's
    upright images are its renders turned 180 degrees, which mirrors u against MuJoCo's v-up rows)."""
    h, w = size
    f = 0.5 * h / np.tan(np.radians(fovy_deg) / 2)
    rot = np.asarray(xmat).reshape(3, 3) @ np.diag([1.0, -1.0, -1.0])  # to a camera looking along +z, y down
    k = np.array([[-f if mirrored else f, 0.0, w / 2], [0.0, f, h / 2], [0.0, 0.0, 1.0]])
    return k @ np.hstack([rot.T, -rot.T @ np.asarray(xpos)[:, None]])
