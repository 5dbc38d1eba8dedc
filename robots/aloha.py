"""ALOHA: two ViperX 300 6-DoF arms with parallel grippers, as gym-aloha's MuJoCo scenes model them.

State and action (14, gym-aloha's units): per arm (left, then right) the waist, shoulder, elbow, forearm roll, wrist
angle and wrist rotate joint angles (radians), then the gripper normalized 0 (closed) .. 1 (open): the state is the
fingers' position, the action the target of the position-controlled fingers. Actions are absolute joint targets at
50 Hz. Cameras: the top view and each wrist (gym-aloha's `top`, `left_wrist`, `right_wrist`; `angle` too).

The gripper frame of each arm is the point 15 cm ahead of its gripper link, between the fingertips (the scene's
site `cali_<side>_site1`), in the scene's world frame (metres, z up). `Kinematics` goes between the joints and those
frames on gym-aloha's own MJCF, the file its scenes step: forward with `mujoco.mj_kinematics`, inverse with mink
(differential IK: a frame task per gripper, the joints' limits, a posture task that keeps the solution near the
seed). MuJoCo, gym-aloha's assets and mink are imported only when kinematics are first used.
"""

from __future__ import annotations

import importlib.util
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .base import Robot
from .layout import Arm, JointLayout

ARMS = ("left", "right")
JOINTS = ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate")
# per arm: 6 joints and the gripper (LeRobot's ALOHA motor names)
NAMES = tuple(f"{side}_{j}" for side in ARMS for j in (*JOINTS, "gripper"))
LAYOUT = JointLayout("aloha", state_dim=14, action_dim=14,
                     arms=(Arm("left", (0, 1, 2, 3, 4, 5), 6), Arm("right", (7, 8, 9, 10, 11, 12), 13)),
                     gripper_closes=-1, gripper_threshold=0.5, track_rows=5)
CAMERAS = {"top": "top", "left_wrist": "left_wrist", "right_wrist": "right_wrist", "angle": "angle"}
KINEMATICS_XML = "bimanual_viperx_transfer_cube.xml"  # any of gym-aloha's joint scenes: the arms are the same
GRIPPER_SITE = "cali_{side}_site1"


def assets_dir() -> Path:
    """gym-aloha's assets folder, found without importing gym-aloha (which imports gymnasium)."""
    spec = importlib.util.find_spec("gym_aloha")
    if spec is None or not spec.submodule_search_locations:
        raise ModuleNotFoundError("ALOHA's kinematics read gym-aloha's MJCF: install the [sim] extra (gym-aloha)")
    return Path(list(spec.submodule_search_locations)[0]) / "assets"


@dataclass(frozen=True)
class IKResult:
    state: np.ndarray  # [14] the joints found, grippers as in the seed
    position_error_m: np.ndarray  # [arms] distance of each gripper frame from its target
    rotation_error_deg: np.ndarray  # [arms]
    iterations: int


LIMIT_SLACK = 0.25  # rad (see Kinematics.ik)


class Kinematics:
    """Forward and inverse kinematics of both arms (see the module docstring). Not thread-safe: one per thread."""

    def __init__(self, xml: str | Path | None = None) -> None:
        import mujoco

        self._mj = mujoco
        spec = mujoco.MjSpec.from_file(str(xml or assets_dir() / KINEMATICS_XML))
        for body in [b for b in spec.bodies if b.first_joint() is not None
                     and b.first_joint().type == mujoco.mjtJoint.mjJNT_FREE]:
            spec.delete(body)  # the scene's objects: kinematics are the arms' alone
        for key in list(spec.keys):
            spec.delete(key)  # keyframes of the full scene's qpos
        self.model = spec.compile()
        self.data = mujoco.MjData(self.model)
        m = self.model
        jid = lambda name: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)  # noqa: E731
        self.qpos_adr = np.array([[m.jnt_qposadr[jid(f"vx300s_{s}/{j}")] for j in JOINTS] for s in ARMS])
        self.finger_adr = np.array([[m.jnt_qposadr[jid(f"vx300s_{s}/{f}_finger")] for f in ("left", "right")]
                                    for s in ARMS])
        self.sites = [GRIPPER_SITE.format(side=s) for s in ARMS]
        self.site_ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, s) for s in self.sites]
        self.lower, self.upper = m.jnt_range[[jid(f"vx300s_{s}/{j}") for s in ARMS for j in JOINTS]].T
        self._ik = None  # mink's configuration and tasks, built on the first ik()

    # ---- state <-> qpos ----
    def _qpos(self, state: np.ndarray) -> np.ndarray:
        q = self.model.qpos0.copy()
        for a, arm in enumerate(LAYOUT.arms):
            q[self.qpos_adr[a]] = state[list(arm.joints)]
            q[self.finger_adr[a]] = (0.021, -0.021)  # the fingers do not move the gripper frame
        return q

    def fk(self, state: np.ndarray) -> np.ndarray:
        """[..., 2, 4, 4]: each arm's gripper frame for states [..., 14] (world frame, metres)."""
        state = np.asarray(state, np.float64)
        flat = state.reshape(-1, LAYOUT.state_dim)
        out = np.zeros((len(flat), len(ARMS), 4, 4))
        for i, s in enumerate(flat):
            self.data.qpos[:] = self._qpos(s)
            self._mj.mj_kinematics(self.model, self.data)
            for a, sid in enumerate(self.site_ids):
                out[i, a, :3, :3] = self.data.site_xmat[sid].reshape(3, 3)
                out[i, a, :3, 3] = self.data.site_xpos[sid]
                out[i, a, 3, 3] = 1.0
        return out.reshape(state.shape[:-1] + (len(ARMS), 4, 4))

    def ik(self, targets: np.ndarray, seed: np.ndarray, arms: tuple[str, ...] = ARMS, *, tol_m: float = 5e-4,
           tol_deg: float = 0.25, max_iters: int = 200, posture_cost: float = 1e-3,
           stage_m: float = 0.03, stage_deg: float = 15.0, damping: float = 1e-2) -> IKResult:
        """Joints that put the gripper frames of `arms` at targets [len(arms), 4, 4], starting from the state
        `seed` [14] (the other arm and both grippers keep the seed's values). Joint limits hold throughout (mink's
        ConfigurationLimit), but for a joint the seed has within LIMIT_SLACK of its limit or past it: there the limit
        is LIMIT_SLACK past the seed. A target far from the seed's pose is approached in stages of at most stage_m and
        stage_deg (the frames move along the straight line and the shortest turn), so the wrist's roll joints follow
        the way there instead of flipping to the other of their two solutions; the last stage iterates until every
        frame is within tol_m and tol_deg, or max_iters in all. `damping` (Levenberg-Marquardt) carries the solution
        through the wrist's singularity (wrist angle near 0, where its two roll joints align) without a flip: on 200
        expert poses from the arms' rest pose, 1e-2 flipped none and missed none (1e-6 flipped 101 of them). Where the
        damped steps have not converged in max_iters, up to max_iters more with a thousandth of the damping finish
        the job on the branch reached."""
        import mink

        if self._ik is None:
            config = mink.Configuration(self.model)
            frames = {s: mink.FrameTask(site, "site", position_cost=1.0, orientation_cost=1.0)
                      for s, site in zip(ARMS, self.sites)}
            posture = mink.PostureTask(self.model, cost=posture_cost)
            limit = mink.ConfigurationLimit(self.model)
            self._ik = (config, frames, posture, [limit], (limit.lower.copy(), limit.upper.copy()))
        config, frames, posture, limits, (lower, upper) = self._ik
        seed = np.asarray(seed, np.float64)
        # MuJoCo's limits are soft: the expert's mocap-driven demos carry the roll joints up to ~0.5 rad past +-pi
        # and the sim follows such targets. A seed near or beyond a limit moves that limit LIMIT_SLACK past the seed,
        # for this call only: else the solver's first step is to leave the demo's branch (a 9 cm miss on such rows)
        q0 = self._qpos(seed)
        limits[0].lower = np.minimum(lower, q0 - LIMIT_SLACK)
        limits[0].upper = np.maximum(upper, q0 + LIMIT_SLACK)
        targets = np.asarray(targets, np.float64).reshape(len(arms), 4, 4)
        moving = [ARMS.index(s) for s in arms]
        config.update(q0)
        posture.set_target(q0)
        start = self.fk(seed)[moving]
        far = max(max(np.linalg.norm(t[:3, 3] - s[:3, 3]) / stage_m, _angle_deg(s[:3, :3], t[:3, :3]) / stage_deg)
                  for s, t in zip(start, targets))
        stages = max(1, int(np.ceil(far)))
        tasks = [posture, *(frames[side] for side in arms)]
        it = 0
        for k in range(1, stages + 1):
            goal = [_between(s, t, k / stages) for s, t in zip(start, targets)]
            for side, g in zip(arms, goal):
                frames[side].set_target(mink.SE3.from_matrix(g))
            last = k == stages
            for _ in range(max_iters if last else 10):
                vel = mink.solve_ik(config, tasks, 1.0, solver="daqp", damping=damping, limits=limits)
                config.integrate_inplace(vel, 1.0)
                it += 1
                pos_err, rot_err = self._errors(config.q, np.array(goal), moving)
                if (pos_err <= tol_m).all() and (rot_err <= tol_deg).all() or it >= max_iters:
                    break
            if it >= max_iters:
                break
        pos_err, rot_err = self._errors(config.q, targets, moving)
        # on the right branch now, near the wrist's singularity the damped steps crawl: finish with light damping
        for _ in range(max_iters):
            if (pos_err <= tol_m).all() and (rot_err <= tol_deg).all():
                break
            vel = mink.solve_ik(config, tasks, 1.0, solver="daqp", damping=damping * 1e-3, limits=limits)
            config.integrate_inplace(vel, 1.0)
            it += 1
            pos_err, rot_err = self._errors(config.q, targets, moving)
        state = seed.copy()
        for a in moving:
            state[list(LAYOUT.arms[a].joints)] = config.q[self.qpos_adr[a]]
        return IKResult(state, pos_err, rot_err, it)

    def _errors(self, q: np.ndarray, targets: np.ndarray, moving: list[int]) -> tuple[np.ndarray, np.ndarray]:
        self.data.qpos[:] = q
        self._mj.mj_kinematics(self.model, self.data)
        pos, rot = [], []
        for target, a in zip(targets, moving):
            sid = self.site_ids[a]
            pos.append(np.linalg.norm(self.data.site_xpos[sid] - target[:3, 3]))
            r = self.data.site_xmat[sid].reshape(3, 3).T @ target[:3, :3]
            rot.append(_angle_deg(self.data.site_xmat[sid].reshape(3, 3), target[:3, :3]))
        return np.array(pos), np.array(rot)


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """The angle of the turn from rotation a to rotation b [3, 3], degrees."""
    return float(np.degrees(np.arccos(np.clip((np.trace(a.T @ b) - 1) / 2, -1.0, 1.0))))


def _between(a: np.ndarray, b: np.ndarray, f: float) -> np.ndarray:
    """The pose [4, 4] a fraction f of the way from pose a to pose b: position along the line, rotation along the
    shortest turn."""
    out = np.eye(4)
    out[:3, 3] = (1 - f) * a[:3, 3] + f * b[:3, 3]
    out[:3, :3] = a[:3, :3] @ _exp(f * _log(a[:3, :3].T @ b[:3, :3]))
    return out


def _log(r: np.ndarray) -> np.ndarray:
    """Rotation matrix [3, 3] -> axis-angle [3] (angles up to pi)."""
    theta = np.arccos(np.clip((np.trace(r) - 1) / 2, -1.0, 1.0))
    if theta < 1e-9:
        return np.zeros(3)
    if np.pi - theta < 1e-6:  # half a turn: the axis from the symmetric part
        axis = np.sqrt(np.clip((np.diag(r) + 1) / 2, 0, None))
        axis *= np.where(np.array([1.0, r[0, 1] + r[1, 0], r[0, 2] + r[2, 0]]) >= 0, 1.0, -1.0)
        return theta * axis / np.linalg.norm(axis)
    w = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    return theta * w / (2 * np.sin(theta))


def _exp(w: np.ndarray) -> np.ndarray:
    from .libero import axisangle2matrix

    return axisangle2matrix(w)


class Aloha(Robot):
    def kinematics(self) -> Kinematics:
        """A new Kinematics (MuJoCo model and IK state) for the calling thread."""
        return Kinematics()

    def hand_poses(self, state: np.ndarray) -> np.ndarray:
        return self.kinematics().fk(state)


ROBOT = Aloha("aloha", dataset_names=("aloha",), state_names=NAMES, action_names=NAMES, cameras=CAMERAS,
              control_hz=50.0, gripper="normalized 0 closed .. 1 open (state: the fingers' position; action: "
              "their target)", layout=LAYOUT)
