"""LIBERO's Panda: robosuite's Panda under the OSC_POSE controller at 20 Hz, as LIBERO's tasks drive it.

State (8): the hand's position (x, y, z, metres, robot frame), the axis-angle of its quaternion (radians; robosuite's
and openpi's conversion, `quat2axisangle`), the two fingers' positions (metres). Actions (7): OSC deltas of the
hand's position and axis-angle, 5 cm and 0.5 rad per unit (robosuite's output_max), in [-1, 1], then the gripper
(-1 open, +1 close). Cameras: the third-person agentview and the wrist camera. Datasets name it "panda" (LeRobot's
robot_type for LIBERO's data).
"""

from __future__ import annotations

import numpy as np

from .base import Robot
from .layout import RobotLayout

# step_m: least squares of the hand's per-step displacement on the action over the expert's demos of the four
# held-out tasks (1.0-1.2 cm per unit). track_rows: the evaluation replans every 5 steps.
LAYOUT = RobotLayout("libero", state_dim=8, action_dim=7, hand_pos=(0, 1, 2), hand_rot=(3, 4, 5), fingers=(6, 7),
                     hand_action=(0, 1, 2), action_m=0.05, step_m=0.011, gripper_action=6, gripper_closes=1,
                     track_rows=5)
CAMERAS = {"image": "agentview", "wrist_image": "robot0_eye_in_hand"}  # protocol name -> LIBERO camera
STATE_NAMES = ("eef_x", "eef_y", "eef_z", "eef_axis_angle_x", "eef_axis_angle_y", "eef_axis_angle_z",
               "gripper_finger_left", "gripper_finger_right")
ACTION_NAMES = ("osc_dx", "osc_dy", "osc_dz", "osc_droll", "osc_dpitch", "osc_dyaw", "gripper_close")
OPEN, CLOSE = -1.0, 1.0  # gripper commands


def quat2axisangle(quat: np.ndarray) -> np.ndarray:
    """(x, y, z, w) quaternion -> axis-angle (3), as robosuite's and openpi's LIBERO code compute it."""
    quat = np.asarray(quat, dtype=np.float64)
    w = float(np.clip(quat[3], -1.0, 1.0))
    den = np.sqrt(1.0 - w * w)
    if den < 1e-8:
        return np.zeros(3)
    return quat[:3] * 2.0 * np.arccos(w) / den


def axisangle2matrix(aa: np.ndarray) -> np.ndarray:
    """Axis-angle [..., 3] -> rotation matrices [..., 3, 3] (Rodrigues)."""
    aa = np.asarray(aa, np.float64)
    theta = np.linalg.norm(aa, axis=-1, keepdims=True)
    k = np.divide(aa, theta, out=np.zeros_like(aa), where=theta > 1e-12)
    kx, ky, kz = k[..., 0], k[..., 1], k[..., 2]
    zero = np.zeros_like(kx)
    cross = np.stack([zero, -kz, ky, kz, zero, -kx, -ky, kx, zero], axis=-1).reshape(*k.shape[:-1], 3, 3)
    s, c = np.sin(theta)[..., None], np.cos(theta)[..., None]
    return np.eye(3) + s * cross + (1 - c) * (cross @ cross)


class Panda(Robot):
    def hand_poses(self, state: np.ndarray) -> np.ndarray:
        """The hand's pose is in the state itself: position and axis-angle."""
        state = np.asarray(state, np.float64)
        pose = np.zeros(state.shape[:-1] + (1, 4, 4))
        pose[..., 0, :3, :3] = axisangle2matrix(state[..., list(LAYOUT.hand_rot)])
        pose[..., 0, :3, 3] = state[..., list(LAYOUT.hand_pos)]
        pose[..., 0, 3, 3] = 1.0
        return pose


ROBOT = Panda("libero", dataset_names=("panda",), state_names=STATE_NAMES, action_names=ACTION_NAMES,
              cameras=CAMERAS, control_hz=20.0, gripper="command -1 opens, +1 closes; state: the fingers' positions "
              "(metres)", layout=LAYOUT)
