"""A camera calibration declared wrong on purpose (`contextflow-eval --calib-noise DEG CM`): what a lab's calibration
is off by, as one consistent error, so anyone can measure what it costs the retargeting."""

from __future__ import annotations

import numpy as np


def perturbed(projection: np.ndarray, degrees: float, cm: float, rng: np.random.Generator) -> np.ndarray:
    """The [3, 4] projection of this camera turned `degrees` about a random axis through its centre and moved `cm` in
    a random direction: the declared camera sees a point X where the true one sees centre + turn (X - centre) +
    shift. The images still come from the true camera."""
    p = np.asarray(projection, np.float64)
    m, p4 = p[:, :3], p[:, 3]
    centre = -np.linalg.solve(m, p4)
    axis, shift = rng.normal(size=3), rng.normal(size=3)
    axis, shift = axis / np.linalg.norm(axis), shift / np.linalg.norm(shift) * cm / 100.0
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    t = np.radians(degrees)
    turn = np.eye(3) + np.sin(t) * k + (1 - np.cos(t)) * (k @ k)
    world = np.eye(4)
    world[:3, :3], world[:3, 3] = turn, centre - turn @ centre + shift
    return p @ world


def declared(calibration: dict[str, np.ndarray], noise: tuple[float, float] | None, seed: int,
             task: str) -> dict[str, np.ndarray]:
    """`calibration` ({camera: [3, 4]}) as declared with `noise` (DEG, CM; None or zeros: as it is), one error per
    (seed, task, camera)."""
    import zlib

    if noise is None or not any(noise):
        return calibration
    return {cam: perturbed(p, noise[0], noise[1], np.random.default_rng([seed, zlib.crc32(task.encode()),
                                                                       zlib.crc32(cam.encode())]))
            for cam, p in calibration.items()}
