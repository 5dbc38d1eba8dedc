"""Scripted experts' planners for the ALOHA suites (aloha_suites.py), in aloha_expert.py's style: end-effector
waypoints relative to the layout's objects, with per-episode noise; aloha_expert.AlohaExpert runs them in the
suite's mocap scene and replays the recorded joint trajectory in the joint-controlled scene.

A planner: (config, layout, start mocap poses [7] of the left and the right arm, rng, noise) -> the left and the
right arm's waypoints. Mocap frames: an arm points along +x (left) / -x (right) at quaternion [1, 0, 0, 0]; a
rotation about world y tilts it down (+ for the left, - for the right); the fingers close along world y.
"""

from __future__ import annotations

import numpy as np

from contextflow.sim_clients import aloha_scenes as scenes
from contextflow.sim_clients.aloha_expert import ExpertNoise, Waypoint, axis_angle_quat, draw_noise, quat_mul, waypoints
from contextflow.sim_clients.aloha_suites import Layout, SuiteConfig

TILT_DEG = 60  # the grasping arm's downward tilt (ACT's)
GRASP_ABOVE_CENTRE = 0.015  # m, the fingertip point above an object's centre when it closes (ACT's cube: 1.5 cm)
CARRY_Z = 0.16  # m, the height objects travel at (clear of the basket's and the box's walls)


def down_quat(hand: str, yaw: float = 0.0) -> np.ndarray:
    """The hand's grasping orientation: tilted down, turned by `yaw` about world z."""
    tilt = axis_angle_quat([0, 1, 0], TILT_DEG if hand == "left" else -TILT_DEG)
    return quat_mul(axis_angle_quat([0, 0, 1], np.rad2deg(yaw)), tilt) if yaw else tilt


def _hold(start: np.ndarray, until: int) -> list[tuple]:
    return [(0, start[:3], start[3:], 0), (until, start[:3], start[3:], 0)]


def _arms(config_hand: str, start_left, start_right, moving: list[tuple], rng, noise, other: list[tuple] | None = None):
    """(left, right) waypoints: the moving hand's plan with noise, the other hand's plan (default: stays put)."""
    start_other = start_right if config_hand == "left" else start_left
    other = other or _hold(start_other, 400)
    plans = (waypoints(moving, *draw_noise(rng, noise, len(moving))), waypoints(other, *draw_noise(rng, noise, len(other))))
    return plans if config_hand == "left" else plans[::-1]


def plan_pick_place(config: SuiteConfig, layout: Layout, start_left: np.ndarray, start_right: np.ndarray,
                    rng: np.random.Generator, noise: ExpertNoise) -> tuple[list[Waypoint], list[Waypoint]]:
    """The hand the basket names picks the object from above, carries it over the basket, lowers it and lets go."""
    kind = scenes.PICK_OBJECTS[config.item]
    obj = np.array(layout.objects[layout.target][:3])
    grasp = np.array([obj[0], obj[1], kind.half_height + GRASP_ABOVE_CENTRE])
    basket = np.array(layout.fixtures["basket"])
    drop = np.array([basket[0], basket[1], 0.11])
    quat = down_quat(config.hand)
    start = start_left if config.hand == "left" else start_right
    moving = [
        (0, start[:3], start[3:], 0),
        (70, grasp + [0, 0, 0.10], quat, 1),  # above the object, open
        (110, grasp, quat, 1),  # down around it
        (135, grasp, quat, 0),  # close
        (170, grasp + [0, 0, CARRY_Z - grasp[2]], quat, 0),  # lift
        (230, [drop[0], drop[1], CARRY_Z], quat, 0),  # over the basket
        (255, drop, quat, 0),  # lower
        (275, drop, quat, 1),  # let go
        (310, drop + [0, 0, 0.08], quat, 1),  # up and away
        (400, drop + [0, 0, 0.08], quat, 1),
    ]
    return _arms(config.hand, start_left, start_right, moving, rng, noise)


def plan_uncap(config: SuiteConfig, layout: Layout, start_left: np.ndarray, start_right: np.ndarray,
               rng: np.random.Generator, noise: ExpertNoise) -> tuple[list[Waypoint], list[Waypoint]]:
    raise NotImplementedError


def plan_put_in_box(config: SuiteConfig, layout: Layout, start_left: np.ndarray, start_right: np.ndarray,
                    rng: np.random.Generator, noise: ExpertNoise) -> tuple[list[Waypoint], list[Waypoint]]:
    raise NotImplementedError
