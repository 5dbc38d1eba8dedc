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
from contextflow.sim_clients.aloha_expert import ExpertNoise, Waypoint, axis_angle_quat, draw_noise, waypoints
from contextflow.sim_clients.aloha_suites import Layout, SuiteConfig

TILT_DEG = 60  # the grasping arm's downward tilt (ACT's)
GRASP_ABOVE_CENTRE = 0.015  # m, the fingertip point above an object's centre when it closes (ACT's cube: 1.5 cm)
CARRY_Z = 0.16  # m, the height objects travel at (clear of the basket's and the box's walls)


def down_quat(hand: str) -> np.ndarray:
    """The hand's grasping orientation: pointing at the other arm, tilted down."""
    return axis_angle_quat([0, 1, 0], TILT_DEG if hand == "left" else -TILT_DEG)


def _hold(start: np.ndarray, until: int) -> list[tuple]:
    return [(0, start[:3], start[3:], 0), (until, start[:3], start[3:], 0)]


def _arms(config_hand: str, start_left, start_right, moving: list[tuple], rng, noise):
    """(left, right) waypoints: the moving hand's plan, the other hand staying at its start; both with noise."""
    other = _hold(start_right if config_hand == "left" else start_left, moving[-1][0])
    plans = (waypoints(moving, *draw_noise(rng, noise, len(moving))),
             waypoints(other, *draw_noise(rng, noise, len(other))))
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
        (330, drop + [0, 0, 0.08], quat, 1),
    ]
    return _arms(config.hand, start_left, start_right, moving, rng, noise)


def plan_uncap(config: SuiteConfig, layout: Layout, start_left: np.ndarray, start_right: np.ndarray,
               rng: np.random.Generator, noise: ExpertNoise) -> tuple[list[Waypoint], list[Waypoint]]:
    """The named hand grasps the pen's body, the other hand the cap while the pen lies there; both lift it, and the
    cap hand pulls along the pen's axis until the cap is off."""
    pen = scenes.PENS[config.item]
    pose = np.array(layout.objects[layout.target])
    centre, yaw = pose[:3], 2 * np.arctan2(pose[6], pose[3])
    axis = np.array([np.cos(yaw), np.sin(yaw), 0.0])  # body -> cap
    z = pen.radius + GRASP_ABOVE_CENTRE
    body = centre - 0.4 * pen.body_half * axis
    cap = centre + pen.cap_offset * axis
    body[2] = cap[2] = z
    first, second = config.hand, "right" if config.hand == "left" else "left"
    starts = {"left": start_left, "right": start_right}
    qa, qb = down_quat(first), down_quat(second)
    lift = np.array([0, 0, 0.06])
    pull = UNCAP_PULL * axis
    a = [
        (0, starts[first][:3], starts[first][3:], 0),
        (70, body + [0, 0, 0.08], qa, 1),
        (110, body, qa, 1),
        (135, body, qa, 0),  # holds the body
        (210, body, qa, 0),
        (250, body + lift, qa, 0),  # lifts with the other hand
        (340, body + lift, qa, 0),
    ]
    b = [
        (0, starts[second][:3], starts[second][3:], 0),
        (110, cap + [0, 0, 0.08], qb, 1),
        (150, cap, qb, 1),
        (175, cap, qb, 0),  # takes the cap
        (210, cap, qb, 0),
        (250, cap + lift, qb, 0),
        (310, cap + lift + pull, qb, 0),  # pulls it off along the axis
        (340, cap + lift + pull, qb, 0),
    ]
    # the two hands hold one pen: once they hold it they lift together (one timing) and keep their grasp offsets
    dxyz_a, dt = draw_noise(rng, noise, len(a))
    dxyz_b, dt_b = draw_noise(rng, noise, len(b))
    dt_b[4:6] = dt[4:6]
    dxyz_a[4:], dxyz_b[4:] = dxyz_a[3], dxyz_b[3]
    plans = {first: waypoints(a, dxyz_a, dt), second: waypoints(b, dxyz_b, dt_b)}
    return plans["left"], plans["right"]


UNCAP_PULL = 0.08  # m the cap hand pulls along the pen (the cap counts as off at aloha_suites.CAP_OPEN_M)


def plan_put_in_box(config: SuiteConfig, layout: Layout, start_left: np.ndarray, start_right: np.ndarray,
                    rng: np.random.Generator, noise: ExpertNoise) -> tuple[list[Waypoint], list[Waypoint]]:
    """The right hand puts the object in the box; then the left hand pushes the open lid over and presses it shut."""
    kind = scenes.BOX_OBJECTS[config.item]
    obj = np.array(layout.objects[layout.target][:3])
    grasp = np.array([obj[0], obj[1], kind.half_height + GRASP_ABOVE_CENTRE])
    box = np.array(layout.fixtures["box"])
    hx = scenes.BOX_HALF[0]
    top = 2 * scenes.BOX_WALL[1]
    drop = np.array([box[0] + 0.01, box[1], top + 0.045])
    qr, ql = down_quat("right"), down_quat("left")
    right = [
        (0, start_right[:3], start_right[3:], 0),
        (70, grasp + [0, 0, 0.10], qr, 1),
        (110, grasp, qr, 1),
        (135, grasp, qr, 0),
        (170, grasp + [0, 0, CARRY_Z - grasp[2]], qr, 0),
        (220, [drop[0], drop[1], CARRY_Z], qr, 0),
        (240, drop, qr, 0),
        (255, drop, qr, 1),  # let go inside the box
        (285, drop + [0.12, 0, 0.08], qr, 1),  # out of the lid's way
        (380, drop + [0.12, 0, 0.08], qr, 1),
    ]
    hinge = np.array([box[0] - hx, box[1], top])
    left = [
        (0, start_left[:3], start_left[3:], 0),
        (200, hinge + [-0.09, 0, 0.09], ql, 0),  # beside the open lid, fingers closed
        (260, hinge + [-0.09, 0, 0.09], ql, 0),
        (300, hinge + [0.03, 0, 0.09], ql, 0),  # push it past upright: it falls shut
        (330, hinge + [hx, 0, 0.05], ql, 0),  # over the lid
        (350, hinge + [hx, 0, 0.025], ql, 0),  # press it down
        (380, hinge + [hx, 0, 0.025], ql, 0),
    ]
    return (waypoints(left, *draw_noise(rng, noise, len(left))),
            waypoints(right, *draw_noise(rng, noise, len(right))))
