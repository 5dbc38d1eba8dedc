"""Scripted ALOHA experts: end-effector waypoints -> mocap scene -> joint trajectory -> replay in the joint scene.

The approach of the ACT work (gym-aloha ships no scripted policy). At reset, from the privileged object poses:
  1. plan end-effector waypoints (time step, xyz, wxyz quaternion, normalized gripper) for each arm, relative to
     the objects, with per-episode noise (`rng`) on the waypoint positions, the hand-over point and the timing;
  2. run them in gym-aloha's mocap-controlled variant of the scene (`bimanual_viperx_end_effector_*.xml`: each
     gripper link welded to a mocap body), same object layout, recording the arm joint positions each step;
  3. `act` then replays that joint trajectory (plus the commanded gripper opening) in the joint-controlled env.
Waypoints are interpolated linearly (xyz, gripper) and by normalized linear blend (quaternion).
Two changes to gym-aloha's mocap scene make it track under MuJoCo 3 (see `MocapScene`): stiff welds, and mocap
bodies that start where the welds hold them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from contextflow.sim_clients.aloha import MAX_STEPS, AlohaTask, get_task
from contextflow.sim_clients.base import Expert, SimEnv

if TYPE_CHECKING:
    from contextflow.sim_clients.aloha_suites import Layout


@dataclass(frozen=True)
class Waypoint:
    t: int  # control step (50 Hz)
    xyz: np.ndarray  # [3] fingertip point (the mocap body, 13.5 cm ahead of the gripper link), world frame (m)
    quat: np.ndarray  # [4] wxyz orientation of the mocap body
    gripper: float  # 0 closed .. 1 open


@dataclass(frozen=True)
class ExpertNoise:
    """Per-episode variation of the scripted plans (uniform, +-), on top of the sampled object layout."""

    xyz: float = 0.004  # m, each waypoint's x and y (not the start pose)
    z: float = 0.002  # m, each waypoint's z (grasp heights leave little room)
    meet: float = 0.01  # m, shift of the meeting point of the two arms (both arms move with it)
    timing: int = 4  # control steps, each waypoint's time (order kept)


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of wxyz quaternions."""
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
    ])


def axis_angle_quat(axis, degrees: float) -> np.ndarray:
    axis = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    half = np.deg2rad(degrees) / 2
    return np.concatenate([[np.cos(half)], np.sin(half) * axis])


def interpolate(waypoints: list[Waypoint], t: int) -> tuple[np.ndarray, np.ndarray, float]:
    """Pose and gripper at step t: linear between the waypoints around t, held after the last."""
    if t <= waypoints[0].t:
        w = waypoints[0]
        return w.xyz, w.quat, w.gripper
    for a, b in zip(waypoints, waypoints[1:]):
        if a.t <= t < b.t:
            f = (t - a.t) / (b.t - a.t)
            quat = (1 - f) * a.quat + f * (b.quat if np.dot(a.quat, b.quat) >= 0 else -b.quat)
            return (1 - f) * a.xyz + f * b.xyz, quat / np.linalg.norm(quat), (1 - f) * a.gripper + f * b.gripper
    w = waypoints[-1]
    return w.xyz, w.quat, w.gripper


def draw_noise(rng: np.random.Generator, noise: ExpertNoise, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Offsets for n waypoints: xyz [n, 3] (m) and time [n] (steps); the first waypoint (start pose) gets none."""
    dxyz = rng.uniform(-1, 1, (n, 3)) * np.array([noise.xyz, noise.xyz, noise.z])
    dt = rng.integers(-noise.timing, noise.timing + 1, n) if noise.timing else np.zeros(n, int)
    dxyz[0], dt[0] = 0.0, 0
    return dxyz, dt


def waypoints(plan: list[tuple], dxyz: np.ndarray, dt: np.ndarray) -> list[Waypoint]:
    """Waypoints from (t, xyz, quat, gripper) tuples plus offsets; times stay strictly increasing."""
    out: list[Waypoint] = []
    for (t, xyz, quat, gripper), d, e in zip(plan, dxyz, dt):
        t = int(t + e) if not out else max(out[-1].t + 1, int(t + e))
        out.append(Waypoint(t, np.asarray(xyz, float) + d, np.asarray(quat, float), float(gripper)))
    return out


# A planner (`AlohaTask.plan` names it): (object poses {free joint: [7]}, start mocap poses [7] of the left and the
# right arm, rng, noise) -> the left and the right arm's waypoints.
def plan_transfer_cube(poses: dict[str, np.ndarray], start_left: np.ndarray, start_right: np.ndarray,
                       rng: np.random.Generator, noise: ExpertNoise) -> tuple[list[Waypoint], list[Waypoint]]:
    """Right arm picks the cube and holds it at the meeting point; then the left arm comes in and takes it.

    ACT's waypoints, except that the left arm waits beside the meeting point until the cube is there (ACT's moves
    in while the cube arrives, brushes it, and gym-aloha's reward reads that touch as the transfer).
    """
    box_xyz = np.asarray(poses["red_box_joint"][:3])
    pick_quat = axis_angle_quat([0, 1, 0], -60)  # tilted down onto the cube
    meet_left_quat = axis_angle_quat([1, 0, 0], 90)  # left gripper turned to grasp across the right's fingers
    meet = np.array([0.0, 0.5, 0.25]) + rng.uniform(-1, 1, 3) * noise.meet
    left = [
        (0, start_left[:3], start_left[3:], 0),
        (100, meet + [-0.1, 0, -0.02], meet_left_quat, 1),  # wait beside the meeting point, open
        (230, meet + [-0.1, 0, -0.02], meet_left_quat, 1),  # until the right arm holds the cube still there
        (270, meet + [0.02, 0, -0.02], meet_left_quat, 1),  # move in around the cube
        (300, meet + [0.02, 0, -0.02], meet_left_quat, 0),  # close
        (350, meet + [-0.1, 0, -0.02], [1, 0, 0, 0], 0),  # pull back with the cube
        (400, meet + [-0.1, 0, -0.02], [1, 0, 0, 0], 0),
    ]
    right = [
        (0, start_right[:3], start_right[3:], 0),
        (90, box_xyz + [0, 0, 0.08], pick_quat, 1),  # above the cube, open
        (130, box_xyz + [0, 0, -0.015], pick_quat, 1),  # down
        (170, box_xyz + [0, 0, -0.015], pick_quat, 0),  # close
        (200, meet + [0.05, 0, 0], pick_quat, 0),  # carry to the meeting point
        (220, meet, pick_quat, 0),
        (300, meet, pick_quat, 0),  # hold while the left arm closes
        (320, meet, pick_quat, 1),  # let go
        (360, meet + [0.1, 0, 0], pick_quat, 1),  # move away
        (400, meet + [0.1, 0, 0], pick_quat, 1),
    ]
    return (waypoints(left, *draw_noise(rng, noise, len(left))),
            waypoints(right, *draw_noise(rng, noise, len(right))))


def plan_insertion(poses: dict[str, np.ndarray], start_left: np.ndarray, start_right: np.ndarray,
                   rng: np.random.Generator, noise: ExpertNoise) -> tuple[list[Waypoint], list[Waypoint]]:
    """Right arm picks the peg, left arm the socket; both meet in the middle and the peg slides in.

    ACT's waypoints, except that the final push ends 1 cm deeper (grippers 9 cm apart, not 10): with grasp noise
    along the peg, ACT's depth left 7% of the pegs short of the pin (measured, 100 episodes).
    """
    peg_xyz, socket_xyz = np.asarray(poses["red_peg_joint"][:3]), np.asarray(poses["blue_socket_joint"][:3])
    pick_quat_right = axis_angle_quat([0, 1, 0], -60)
    pick_quat_left = axis_angle_quat([0, 1, 0], 60)
    meet = np.array([0.0, 0.5, 0.15]) + rng.uniform(-1, 1, 3) * noise.meet
    lift_right = 0.00715  # ACT's height offset of the right (peg) arm at the meeting point
    left = [
        (0, start_left[:3], start_left[3:], 0),
        (120, socket_xyz + [0, 0, 0.08], pick_quat_left, 1),
        (170, socket_xyz + [0, 0, -0.03], pick_quat_left, 1),
        (220, socket_xyz + [0, 0, -0.03], pick_quat_left, 0),
        (285, meet + [-0.1, 0, 0], pick_quat_left, 0),
        (340, meet + [-0.045, 0, 0], pick_quat_left, 0),
        (400, meet + [-0.045, 0, 0], pick_quat_left, 0),
    ]
    right = [
        (0, start_right[:3], start_right[3:], 0),
        (120, peg_xyz + [0, 0, 0.08], pick_quat_right, 1),
        (170, peg_xyz + [0, 0, -0.03], pick_quat_right, 1),
        (220, peg_xyz + [0, 0, -0.03], pick_quat_right, 0),
        (285, meet + [0.1, 0, lift_right], pick_quat_right, 0),
        (340, meet + [0.045, 0, lift_right], pick_quat_right, 0),
        (400, meet + [0.045, 0, lift_right], pick_quat_right, 0),
    ]
    # The peg has ~8 mm of clearance in the socket: the arms share their timing and the offsets of the meeting
    # waypoints (the pair moves together); the approach and grasp waypoints vary per arm.
    dxyz_left, dt = draw_noise(rng, noise, len(left))
    dxyz_right, _ = draw_noise(rng, noise, len(right))
    dxyz_right[4:] = dxyz_left[4:]
    return waypoints(left, dxyz_left, dt), waypoints(right, dxyz_right, dt)


class MocapScene:
    """gym-aloha's end-effector (mocap) variant of a task's scene: waypoints in, joint trajectory out."""

    def __init__(self, task: "str | AlohaTask"):
        from dm_control import mujoco as dm_mujoco
        from dm_control.rl import control
        from gym_aloha.constants import ASSETS_DIR, DT
        from gym_aloha.tasks.sim_end_effector import BimanualViperXEndEffectorTask

        self.task = get_task(task)
        if isinstance(self.task, AlohaTask):
            self._physics = dm_mujoco.Physics.from_xml_path(str(ASSETS_DIR / self.task.mocap_xml))
        else:  # a suite configuration: the suite's end-effector scene (aloha_scenes.py)
            from contextflow.sim_clients.aloha_scenes import make_physics

            self._physics = make_physics(self.task.suite, mocap=True)
        # Each weld holds its gripper link 13.5 cm behind the mocap body (MuJoCo's relpose from qpos0): the mocap
        # pose is the fingertip point, which is what the waypoints target. The scene's weld is soft (solimp
        # .25 .25): under MuJoCo 3 the arms' joint friction then leaves the fingertips 5-10 cm behind the mocap
        # and the grasps miss; a stiff weld tracks to a few mm (measured), as the scripted plans assume.
        self._physics.model.eq_solimp[:, :3] = [0.95, 0.99, 0.001]
        self._robots = BimanualViperXEndEffectorTask()  # its initialize_robots sets arms, mocaps, grippers
        self._n_sub_steps = control.compute_n_steps(DT, self._physics.timestep())

    def reset(self, object_poses: "dict[str, np.ndarray] | Layout") -> tuple[np.ndarray, np.ndarray]:
        """Arms at gym-aloha's start pose, objects at `object_poses` (a suite's: its Layout); returns the start
        mocap poses [7] (L, R).

        gym-aloha puts the mocap bodies at the gripper links' start positions, 13.5 cm behind where the welds
        hold them, so its arms jump at the first step; here each mocap starts where its weld already holds.
        """
        import mujoco

        physics = self._physics
        with physics.reset_context():
            self._robots.initialize_robots(physics)
            if isinstance(self.task, AlohaTask):
                for name in self.task.objects:
                    physics.named.data.qpos[name] = object_poses[name]
            else:
                from contextflow.sim_clients.aloha_suites import apply_layout

                apply_layout(physics, object_poses)
        model, data = physics.model, physics.data
        for eq in range(model.neq):  # weld: gripper = mocap * relpose  =>  mocap = gripper * relpose^-1
            mocap = model.body_mocapid[model.eq_obj1id[eq]]
            gripper = model.eq_obj2id[eq]
            rel_pos, rel_quat = model.eq_data[eq, 3:6], model.eq_data[eq, 6:10]
            inv = np.zeros(4)
            mujoco.mju_negQuat(inv, rel_quat)
            quat = quat_mul(data.xquat[gripper], inv)
            offset = np.zeros(3)
            mujoco.mju_rotVecQuat(offset, rel_pos, quat)
            data.mocap_quat[mocap] = quat
            data.mocap_pos[mocap] = data.xpos[gripper] - offset
        physics.forward()
        return (np.concatenate([data.mocap_pos[0], data.mocap_quat[0]]),
                np.concatenate([data.mocap_pos[1], data.mocap_quat[1]]))

    def run(self, left: list[Waypoint], right: list[Waypoint], n_steps: int) -> np.ndarray:
        """The joint-space actions [n_steps, 14] that follow the waypoints (gym-aloha action units)."""
        from gym_aloha.constants import unnormalize_puppet_gripper_position

        physics, data = self._physics, self._physics.data
        actions = np.zeros((n_steps, 14))
        for t in range(n_steps):
            grippers = []
            for arm, waypoints in enumerate((left, right)):
                xyz, quat, gripper = interpolate(waypoints, t)
                data.mocap_pos[arm] = xyz
                data.mocap_quat[arm] = quat
                grippers.append(gripper)
            g = [unnormalize_puppet_gripper_position(x) for x in grippers]
            data.ctrl[:] = [g[0], -g[0], g[1], -g[1]]
            physics.step(self._n_sub_steps)
            qpos = data.qpos
            actions[t] = np.concatenate([qpos[0:6], [grippers[0]], qpos[8:14], [grippers[1]]])
        return actions


class AlohaExpert(Expert):
    """Plans at reset (one mocap rollout of the whole episode, no rendering), then replays the joint trajectory."""

    def __init__(self, task: "str | AlohaTask", noise: ExpertNoise = ExpertNoise(), n_steps: int = MAX_STEPS):
        self.task = get_task(task)
        if isinstance(self.task, AlohaTask):
            self._plan = globals()[self.task.plan]  # a planner of this module, by the name the task gives
        else:  # a suite's planner: (config, layout, start poses, rng, noise) -> waypoints per arm
            from contextflow.sim_clients import aloha_suite_experts

            plan = getattr(aloha_suite_experts, self.task.plan)
            self._plan = lambda layout, *rest: plan(self.task, layout, *rest)
        self.noise = noise
        self.n_steps = int(n_steps)
        self._scene = MocapScene(self.task)
        self._actions: np.ndarray | None = None
        self._t = 0
        self.waypoints: dict[str, list[Waypoint]] = {}

    def reset(self, env: SimEnv, rng: np.random.Generator) -> None:
        if getattr(env, "task", None) != self.task:
            raise ValueError(f"env: expected an ALOHA {self.task.name} env, got {type(env).__name__} "
                             f"task={getattr(getattr(env, 'task', None), 'name', None)!r}")
        poses = env.object_poses() if isinstance(self.task, AlohaTask) else env.layout
        start_left, start_right = self._scene.reset(poses)
        left, right = self._plan(poses, start_left, start_right, rng, self.noise)
        self.waypoints = {"left": left, "right": right}
        n_steps = self.n_steps
        if not isinstance(self.task, AlohaTask):  # a suite's plan ends at its last waypoint; act() then holds it
            n_steps = min(n_steps, max(left[-1].t, right[-1].t) + 1)
        self._actions = self._scene.run(left, right, n_steps)
        self._t = 0

    def act(self, env: SimEnv) -> np.ndarray:
        if self._actions is None:
            raise RuntimeError("AlohaExpert: call reset(env, rng) after env.reset and before act")
        action = self._actions[min(self._t, len(self._actions) - 1)]
        self._t += 1
        return action.astype(np.float32)

    @property
    def trajectory(self) -> np.ndarray:
        """The planned joint trajectory [n_steps, 14] of the current episode."""
        if self._actions is None:
            raise RuntimeError("AlohaExpert: no episode planned yet")
        return self._actions


def make_aloha_expert(task: "str | AlohaTask") -> AlohaExpert:
    """The scripted expert for a task of `aloha.TASKS` (or its gym-aloha id, or a suite configuration)."""
    return AlohaExpert(task)
