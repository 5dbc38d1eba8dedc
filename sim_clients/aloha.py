"""ALOHA driver: gym-aloha's bimanual ViperX MuJoCo scenes (the tasks of `TASKS`, and the configurations of the
paper's three suites on the same scene, aloha_suites.py) as a `SimEnv`.

gym-aloha's own env renders three 640x480 views (shadow map 4096, 4x multisampling) on every step, which dominates
its step time on a CPU. This driver keeps gym-aloha's scenes, tasks, layouts and reward, but drives the dm_control physics and task
directly (as dm_control's `control.Environment.step` does: `task.before_step`, `physics.step(n_sub_steps)`,
`task.get_reward`) and renders only the configured cameras, at the configured size, shadows off, and only when
`observation(render=True)` asks.

Units (gym-aloha's convention), 14 values for both state and action:
    [left waist, shoulder, elbow, forearm_roll, wrist_angle, wrist_rotate (rad), left gripper (0 closed .. 1 open),
     right ... (same 7)]
The state is gym-aloha's `agent_pos` (joint positions, normalized finger position); the action is absolute joint
position targets and a normalized gripper target. 50 Hz. Success: gym-aloha's reward reaches 4 (its episodes end
there too); a suite's reward is its progress, 4 its success predicate.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from contextflow.robots.aloha import ROBOT as ALOHA
from contextflow.sim_clients.base import SimEnv

if TYPE_CHECKING:
    from contextflow.sim_clients.aloha_suites import SuiteConfig

os.environ.setdefault("MUJOCO_GL", "egl")



@dataclass(frozen=True)
class AlohaTask:
    """One gym-aloha task: what the driver and the scripted expert know about it. The names of gym-aloha's pieces
    and of the planner are looked up when a scene or an expert is built (gym-aloha is imported only then)."""

    name: str
    prompt: str
    scene_xml: str  # the joint-controlled scene, in gym-aloha's assets
    mocap_xml: str  # its end-effector (mocap) variant, in which the expert plans
    sim_task: str  # the class in gym_aloha.tasks.sim that resets the scene and gives the reward
    sample_poses: str  # the function in gym_aloha.utils: seed -> the objects' poses (one array or a tuple)
    objects: tuple[str, ...]  # the objects' free joints, in the order of gym-aloha's env_state (qpos[16:])
    plan: str  # the expert's planner in aloha_expert.py (object poses, start poses, rng, noise -> waypoints per arm)
    gym_ids: tuple[str, ...] = ()  # gym-aloha's gymnasium ids of the same scene, accepted as aliases


TASKS: dict[str, AlohaTask] = {t.name: t for t in (
    AlohaTask("transfer_cube", "transfer the cube from the right arm to the left arm",
              scene_xml="bimanual_viperx_transfer_cube.xml", mocap_xml="bimanual_viperx_end_effector_transfer_cube.xml",
              sim_task="TransferCubeTask", sample_poses="sample_box_pose", objects=("red_box_joint",),
              plan="plan_transfer_cube", gym_ids=("AlohaTransferCube-v0", "gym_aloha/AlohaTransferCube-v0")),
    AlohaTask("insertion", "insert the peg into the socket",
              scene_xml="bimanual_viperx_insertion.xml", mocap_xml="bimanual_viperx_end_effector_insertion.xml",
              sim_task="InsertionTask", sample_poses="sample_insertion_pose",
              objects=("red_peg_joint", "blue_socket_joint"),
              plan="plan_insertion", gym_ids=("AlohaInsertion-v0", "gym_aloha/AlohaInsertion-v0")),
)}

MAX_STEPS = 400  # gym-aloha registers 300; LeRobot and ACT evaluate 400
SUCCESS_REWARD = 4
# What the 14 state and action dims mean, the cameras, the rate and the kinematics: robots/aloha.py
STATE_DIM, ACTION_DIM = ALOHA.state_dim, ALOHA.action_dim
JOINT_NAMES = ALOHA.state_names  # per arm: 6 joints and the gripper (LeRobot's ALOHA motor names)
FIXED_CAMERAS = ("top", "angle")  # cameras that stay put: they can be calibrated (the wrist cameras move)


def get_task(task: "str | AlohaTask | SuiteConfig") -> "AlohaTask | SuiteConfig":
    """The task named `task`: a name of TASKS, a gym-aloha id, or a suite configuration of aloha_suites.CONFIGS
    (e.g. pick_place/banana/left); ValueError names the choices."""
    from contextflow.sim_clients.aloha_suites import SuiteConfig, get_config

    if isinstance(task, (AlohaTask, SuiteConfig)):
        return task
    found = TASKS.get(task) or next((t for t in TASKS.values() if task in t.gym_ids), None) or get_config(task)
    if found is None:
        ids = [i for t in TASKS.values() for i in t.gym_ids if "/" in i]
        raise ValueError(f"unknown ALOHA task {task!r}: expected one of {', '.join(TASKS)} "
                         f"(or a gym-aloha id: {', '.join(ids)}; or a suite configuration such as "
                         "pick_place/banana/left: python -m contextflow.sim_clients.aloha_suites lists them)")
    return found


def resolve_task(task: str) -> str:
    """The driver's task name for `task` (a name of TASKS, a gym-aloha id or a suite configuration)."""
    return get_task(task).name


def layout_seed(seed: int, episode_index: int) -> int:
    """The seed gym-aloha's pose sampler gets for episode `episode_index` of a driver made with `seed`."""
    return int(np.random.SeedSequence([int(seed), int(episode_index)]).generate_state(1)[0])


def sample_object_poses(task: "str | AlohaTask", seed: int) -> np.ndarray:
    """gym-aloha's seeded layout: [7 per object] xyz + wxyz quaternion, objects in the order of the task's `objects`."""
    from gym_aloha import utils

    poses = getattr(utils, get_task(task).sample_poses)(seed)
    return np.concatenate(poses) if isinstance(poses, tuple) else poses


class AlohaEnv(SimEnv):
    """One gym-aloha scene (joint-position controlled), rendering only `cameras` at `image_size` on request.

    `task` is one of gym-aloha's tasks (TASKS) or a suite configuration (aloha_suites.py: gym-aloha's scene with
    the suite's objects; the same state, actions, cameras and rate; reward 4 is the suite's success predicate).

    multisample: MSAA samples of the offscreen buffer (gym-aloha's scene asks for 4; 0 renders faster on a CPU
    and is the default — the policy sees 224x224 images either way).
    end_on_success: `done()` once the reward first reaches 4, as gym-aloha's episodes terminate (default). False
    runs every episode to max_steps (full-length demonstrations: the hand-over completes and the arms retreat);
    `success()` stays latched either way.
    fixed_size: (H, W) the fixed cameras (top, angle) render at instead of image_size: the larger images a server's
    localizer reads (metadata sampling `localize_image_size`); the client resizes them for the model.
    """

    state_dim = STATE_DIM
    action_dim = ACTION_DIM
    state_names = action_names = JOINT_NAMES  # joint positions (rad); the grippers normalized, 0 closed .. 1 open

    def __init__(
        self,
        task: "str | AlohaTask | SuiteConfig",
        image_size: tuple[int, int] = (224, 224),
        cameras: tuple[str, ...] = ("top",),
        seed: int = 0,
        max_steps: int = MAX_STEPS,
        multisample: int = 0,
        end_on_success: bool = True,
        fixed_size: tuple[int, int] | None = None,
    ):
        from dm_control import mujoco as dm_mujoco
        from dm_control.rl import control
        from gym_aloha.constants import ASSETS_DIR, DT
        from gym_aloha.tasks import sim

        self.task = get_task(task)
        self.prompt = self.task.prompt
        self.seed = int(seed)
        self.max_steps = int(max_steps)
        self.end_on_success = bool(end_on_success)
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.fixed_size = None if fixed_size is None else (int(fixed_size[0]), int(fixed_size[1]))
        self.cameras = tuple(cameras)
        if not self.cameras:
            raise ValueError("cameras: expected at least one camera name, got none")
        if min(self.image_size) < 1:
            raise ValueError(f"image_size: expected (H, W) >= 1, got {image_size!r}")

        self.layout = None  # a suite episode's Layout (aloha_suites.sample_layout), set at reset
        if isinstance(self.task, AlohaTask):
            self._physics = dm_mujoco.Physics.from_xml_path(str(ASSETS_DIR / self.task.scene_xml))
            self._sim_task = getattr(sim, self.task.sim_task)()
        else:
            from contextflow.sim_clients import aloha_scenes, aloha_suites

            self._physics = aloha_scenes.make_physics(self.task.suite)
            self._sim_task = aloha_suites.make_sim_task(self.task)
        self._box_pose = sim.BOX_POSE  # gym-aloha's module-level slot its tasks read at reset
        self._n_sub_steps = control.compute_n_steps(DT, self._physics.timestep())

        model = self._physics.model
        known = [model.id2name(i, "camera") for i in range(model.ncam)]
        unknown = [c for c in self.cameras if c not in known]
        if unknown:
            raise ValueError(f"cameras: {unknown} not in the {self.task.name} scene; expected some of {known}")
        # Rendering settings live in the model; they change only how images look, not the physics.
        model.light_castshadow[:] = 0
        model.vis.quality.offsamples = int(multisample)
        for h, w in (self.image_size, self.fixed_size or self.image_size):
            model.vis.global_.offheight = max(int(model.vis.global_.offheight), h)
            model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), w)
        self._renderers: dict[tuple[int, int], Any] = {}  # by size, made on the first render (state-only: no GL)
        self._film_renderer = None  # videos' (view): at their own size

        self.episode_index: int | None = None
        self.steps = 0
        self.reward = 0.0
        self._success = False

    # ---- SimEnv ----
    def reset(self, episode_index: int) -> None:
        self.episode_index = int(episode_index)
        seed = layout_seed(self.seed, self.episode_index)
        if isinstance(self.task, AlohaTask):
            self._box_pose[0] = sample_object_poses(self.task, seed)
        else:
            from contextflow.sim_clients.aloha_suites import sample_layout

            self.layout = self._sim_task.layout = sample_layout(self.task, seed)
        with self._physics.reset_context():
            self._sim_task.initialize_episode(self._physics)
        self.steps = 0
        self.reward = 0.0
        self._success = False

    def observation(self, render: bool = True) -> dict[str, Any]:
        self._require_reset()
        obs: dict[str, Any] = {"state": self.state(), "prompt": self.prompt}
        if render:
            obs["images"] = {cam: self.render(cam) for cam in self.cameras}
        return obs

    def step(self, action: np.ndarray) -> None:
        self._require_reset()
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (ACTION_DIM,):
            raise ValueError(f"action: expected shape ({ACTION_DIM},), got {action.shape}")
        if not np.isfinite(action).all():
            raise ValueError("action: expected finite values, got NaN or inf")
        self._sim_task.before_step(action, self._physics)
        self._physics.step(self._n_sub_steps)
        self._sim_task.after_step(self._physics)
        self.reward = float(self._sim_task.get_reward(self._physics))
        self.steps += 1
        self._success = self._success or self.reward == SUCCESS_REWARD

    def success(self) -> bool:
        return self._success

    def done(self) -> bool:
        return (self.end_on_success and self._success) or self.steps >= self.max_steps

    def close(self) -> None:
        for renderer in (*self._renderers.values(), self._film_renderer):
            if renderer is not None:
                renderer.close()
        self._renderers, self._film_renderer = {}, None

    # ---- beyond the interface: what experts and videos read ----
    def state(self) -> np.ndarray:
        """gym-aloha's agent_pos: float32 [14]."""
        return self._sim_task.get_qpos(self._physics).astype(np.float32)

    def size_of(self, camera: str) -> tuple[int, int]:
        """(H, W) the camera renders at: fixed_size for a fixed camera where set, else image_size."""
        return self.fixed_size if self.fixed_size is not None and camera in FIXED_CAMERAS else self.image_size

    def render(self, camera: str) -> np.ndarray:
        """uint8 [H, W, 3] from the named camera at its size (`size_of`; any camera of the scene, not only
        `cameras`)."""
        import mujoco

        size = self.size_of(camera)
        if size not in self._renderers:
            self._renderers[size] = mujoco.Renderer(self._physics.model.ptr, *size)
        renderer = self._renderers[size]
        renderer.update_scene(self._physics.data.ptr, camera=camera)
        return renderer.render().copy()

    def view(self, size: int) -> dict[str, np.ndarray]:
        """{camera: uint8 [size, size, 3]} for people (videos): each camera rendered at that size, not scaled up."""
        import mujoco

        model = self._physics.model
        model.vis.global_.offheight = max(int(model.vis.global_.offheight), size)
        model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), size)
        if self._film_renderer is None or self._film_renderer.height != size:
            self._film_renderer = mujoco.Renderer(model.ptr, size, size)
        out = {}
        for cam in self.cameras:
            self._film_renderer.update_scene(self._physics.data.ptr, camera=cam)
            out[cam] = self._film_renderer.render().copy()
        return out

    def calibration(self) -> dict[str, np.ndarray]:
        """The fixed cameras among `cameras` (the top and angle views; the wrist cameras move with the hands), each as
        its [3, 4] projection to the upright image at its size (`size_of`; sim_clients/cameras.py)."""
        from contextflow.sim_clients.cameras import pinhole

        model, data = self._physics.model, self._physics.data
        out = {}
        for cam in self.cameras:
            if cam in FIXED_CAMERAS:
                cid = model.name2id(cam, "camera")
                out[cam] = pinhole(model.cam_fovy[cid], data.cam_xpos[cid], data.cam_xmat[cid], self.size_of(cam))
        return out

    def object_poses(self) -> dict[str, np.ndarray]:
        """Privileged object state: {free joint name: [7] xyz + wxyz quaternion} (cube, or peg and socket; a suite's
        every object, those the layout leaves out on the hidden shelf)."""
        qpos = self._physics.named.data.qpos
        return {name: np.array(qpos[name], dtype=np.float64) for name in self.task.objects}

    def labels(self) -> dict[str, np.ndarray]:
        """Suites only: the target object's and the destination's (basket, cap, box) world positions, float32 [3]
        each (`target_pos`, `destination_pos`), for localizer and retargeting training."""
        self._require_reset()
        if self.layout is None:
            raise NotImplementedError(f"ALOHA {self.task.name} records no simulator labels (the suites do)")
        from contextflow.sim_clients.aloha_suites import labels

        return labels(self._physics, self.task, self.layout)

    @property
    def physics(self):
        """The dm_control Physics of the scene (read it; stepping it outside `step` desynchronizes the counters)."""
        return self._physics

    def _require_reset(self) -> None:
        if self.episode_index is None:
            raise RuntimeError("AlohaEnv: call reset(episode_index) before observation() or step()")

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass


def make_aloha_env(
    task: "str | AlohaTask | SuiteConfig",
    image_size: tuple[int, int] = (224, 224),
    cameras: tuple[str, ...] = ("top",),
    seed: int = 0,
    end_on_success: bool = True,
    fixed_size: tuple[int, int] | None = None,
) -> AlohaEnv:
    """An ALOHA scene for a task of `TASKS` (or its gym-aloha id, or a suite configuration); episode i's layout is
    fixed by (seed, i)."""
    return AlohaEnv(task, image_size=image_size, cameras=cameras, seed=seed, end_on_success=end_on_success,
                    fixed_size=fixed_size)
