"""LIBERO driver: one task of a LIBERO suite as a `SimEnv` speaking protocol observations.

Tasks come from PyPI `libero` (bddl files, init states, success predicates); the robot is robosuite's Panda with the
OSC_POSE controller at 20 Hz. Conventions follow the LIBERO evaluation of openpi and of the paper:

- `reset(i)` restores the suite's i-th init state (LIBERO ships 50 per task), then runs `settle_steps` of the
  do-nothing action [0,0,0,0,0,0,-1] (not counted in `max_steps`). Indices past the last init state start from a
  fresh layout that LIBERO samples from the task's bddl regions, seeded by the index (deterministic).
- Observation: cameras "image" (agentview) and "wrist_image" (eye-in-hand), rendered at `render_size`, turned by
  180° (LIBERO renders upside down) and resized with padding to `image_size`; state (8) = eef position (3) +
  axis-angle of the eef quaternion (3) + gripper finger positions (2).
- Action (7): OSC delta position (3) and delta axis-angle (3), each in [-1, 1], and gripper (-1 open, +1 close).
- Success: LIBERO's own predicate over the task's bddl goal. Max steps per suite below.
- `env.move = Move(target_cm=(10, 10))` moves the task's objects after every reset (sim_clients/displace.py: seeded,
  collision-free, settled); `env.moved` says what the last reset moved.

Rendering dominates CPU time, so nothing is rendered unless `observation(render=True)` asks for it; an env built
with `render=False` has no renderer at all (experts measuring success). `fast_render=True` turns off the table's
reflection, which re-renders the scene (docs/EXPERTS.md has the speeds; the images lose the faint mirror image:
train and evaluate with the same setting).
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..datasets import SEG_ROLES, task_key
from ..protocol import resize_with_pad, rotate_180
from ..robots.libero import ROBOT as PANDA
from ..robots.libero import quat2axisangle
from .base import SimEnv
from .cameras import pinhole
from .displace import Move, Moved, place, settled

MAX_STEPS = {"libero_spatial": 220, "libero_object": 280, "libero_goal": 300, "libero_10": 520, "libero_90": 400}
SUITES = tuple(MAX_STEPS)
CAMERAS = PANDA.cameras  # protocol name -> LIBERO camera
SETTLE_ACTION = np.array([0, 0, 0, 0, 0, 0, -1], dtype=np.float32)
MOVE_SETTLE_STEPS = 20  # after objects were moved (displace.py): a lifted bowl drops its last mm and stops
# Simulator labels (`labels()`, training-only supervision): each pixel's role, datasets' SEG_ROLES.
SEG_BACKGROUND, SEG_ROBOT, SEG_TARGET, SEG_DESTINATION, SEG_OTHER = range(len(SEG_ROLES))
_MJOBJ_GEOM = 5  # mujoco.mjtObj.mjOBJ_GEOM: the object type of a segmentation pixel that shows a geom


def _import_libero():
    """Import LIBERO without a prompt or a download (assets linked, config written: setup_libero)."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    from . import setup_libero

    setup_libero.ensure()
    logging.getLogger("robosuite").setLevel(logging.ERROR)
    import libero.libero  # noqa: F401  (reads LIBERO_CONFIG_PATH)
    from libero.libero import get_libero_path

    try:
        from libero.libero import benchmark
    except ModuleNotFoundError as exc:
        if exc.name != "torch":
            raise
        raise ModuleNotFoundError("LIBERO's task list imports torch (it stores init states as torch files): "
                                  "install torch (the CPU build is enough)", name="torch") from exc

    return benchmark, get_libero_path


@dataclass(frozen=True)
class LiberoTask:
    suite: str
    index: int
    name: str
    language: str
    bddl_path: Path
    init_states_path: Path

    @property
    def max_steps(self) -> int:
        return MAX_STEPS[self.suite]


def list_tasks(suite: str) -> list[LiberoTask]:
    """The tasks of a suite in LIBERO's benchmark order."""
    if suite not in MAX_STEPS:
        raise ValueError(f"unknown LIBERO suite {suite!r}; expected one of {', '.join(SUITES)}")
    benchmark, get_libero_path = _import_libero()
    bench = benchmark.get_benchmark_dict()[suite]()
    bddl_root, init_root = Path(get_libero_path("bddl_files")), Path(get_libero_path("init_states"))
    return [
        LiberoTask(suite, i, t.name, t.language, bddl_root / t.problem_folder / t.bddl_file,
                   init_root / t.problem_folder / t.init_states_file)
        for i, t in enumerate(bench.tasks)
    ]


def find_task(suite: str, task: int | str) -> LiberoTask:
    """A task by index ("3" too) or by language (matched by `task_key`: exact, else a unique substring)."""
    tasks = list_tasks(suite)
    if isinstance(task, int) or (isinstance(task, str) and task.strip().isdigit()):
        i = int(task)
        if not 0 <= i < len(tasks):
            raise ValueError(f"{suite} has tasks 0..{len(tasks) - 1}, got index {i}")
        return tasks[i]
    want = task_key(task)
    exact = [t for t in tasks if task_key(t.language) == want]
    if exact:
        return exact[0]
    partial = [t for t in tasks if want in task_key(t.language)]
    if len(partial) == 1:
        return partial[0]
    hint = "; ".join(f"{t.index}: {t.language}" for t in (partial or tasks))
    raise ValueError(f"{'ambiguous' if partial else 'no'} {suite} task matches {task!r} ({hint})")


def load_init_states(path: str | os.PathLike) -> np.ndarray:
    """A `.init` / `.pruned_init` file (a torch zip holding one pickled float64 array [N, state]) without running
    arbitrary pickles: torch's weights_only unpickler with only numpy's array reconstruction allowed."""
    import torch

    allowed = [np.core.multiarray._reconstruct, np.ndarray, np.dtype]
    allowed += [type(np.dtype(t)) for t in ("f8", "f4", "i8", "i4", "u1", "b1")]
    with torch.serialization.safe_globals(allowed):
        states = torch.load(path, weights_only=True, map_location="cpu")
    states = np.asarray(states.numpy() if hasattr(states, "numpy") else states, dtype=np.float64)
    if states.ndim != 2:
        raise ValueError(f"{path}: expected init states [N, state_size], got shape {states.shape}")
    return states


class LiberoEnv(SimEnv):
    """One LIBERO task (suite + index or language) as a SimEnv."""

    robot = PANDA  # what the state and action dims mean (robots/libero.py)
    cameras = tuple(CAMERAS)
    state_dim = PANDA.state_dim
    action_dim = PANDA.action_dim
    state_names = PANDA.state_names
    action_names = PANDA.action_names

    def __init__(self, suite: str, task: int | str, image_size: tuple[int, int] | int = 224,
                 render_size: int = 256, render: bool = True, settle_steps: int = 10,
                 max_steps: int | None = None, fast_render: bool = False):
        self.task = task if isinstance(task, LiberoTask) else find_task(suite, task)
        self.suite = self.task.suite
        self.prompt = self.task.language
        self.image_size = (image_size, image_size) if isinstance(image_size, int) else tuple(image_size)
        self.render_size = int(render_size)
        self.settle_steps = int(settle_steps)
        self.max_steps = int(max_steps or self.task.max_steps)
        self.init_states = load_init_states(self.task.init_states_path)
        self._can_render = bool(render)
        _import_libero()
        from libero.libero.envs import OffScreenRenderEnv

        # Cameras are rendered on demand (observation), never by robosuite's per-step observables.
        self._env = OffScreenRenderEnv(
            bddl_file_name=str(self.task.bddl_path), has_offscreen_renderer=self._can_render,
            use_camera_obs=False, camera_heights=self.render_size, camera_widths=self.render_size,
            hard_reset=False, ignore_done=True,
        )
        self.fast_render = bool(fast_render)
        self._raw_obs: dict[str, Any] = {}
        self._steps = 0
        self._success = False
        self._geom_roles: np.ndarray | None = None  # geom id -> SEG_* (labels(); the scene's geoms never change)
        # Objects moved away from the layout after each reset (sim_clients/displace.py; None: as the layout has them)
        self.move: Move | None = None
        self.moved: Moved | None = None  # what the last reset's move did

    # --- SimEnv -----------------------------------------------------------------------------------------------
    @property
    def num_init_states(self) -> int:
        return len(self.init_states)

    def reset(self, episode_index: int) -> None:
        # A soft reset (hard_reset=False: no model rebuild) keeps the Panda gripper's integrated command; a hard
        # reset would rebuild it at zero. Zero it so that reset(i) is the same episode whatever ran before.
        for robot in self.raw.robots:
            gripper = getattr(robot, "gripper", None)
            if hasattr(gripper, "current_action"):
                gripper.current_action = np.zeros_like(gripper.current_action)
        # LIBERO's reset samples the fixtures' placement (e.g. the cabinet within its region) from np.random even
        # when an init state follows (init states hold joint positions, not the fixtures' poses): seed it per
        # episode so that reset(i) is the same episode every time (then restore the caller's random state).
        saved = np.random.get_state()
        np.random.seed(episode_index % 2**32)
        try:
            self._raw_obs = self._env.reset()
        finally:
            np.random.set_state(saved)
        if episode_index < len(self.init_states):
            # Also forget the solver's warm start and everything else of the last episode.
            self.raw.sim.reset()
            self._raw_obs = self._env.set_init_state(self.init_states[episode_index])
        self._settle(self.settle_steps)
        self.moved = None
        if self.move is not None and self.move.active:
            self.moved = place(self, self.move, f"{self.suite}/{self.task.index}", episode_index)
            self._settle(max(self.settle_steps, MOVE_SETTLE_STEPS))
            settled(self, self.moved)
        self._steps = 0
        self._success = bool(self._env.check_success())

    def _settle(self, steps: int) -> None:
        for _ in range(steps):
            self._raw_obs, _, _, _ = self._env.step(SETTLE_ACTION)

    def observation(self, render: bool = True) -> dict[str, Any]:
        obs: dict[str, Any] = {"state": self.state(), "prompt": self.prompt}
        if render:
            obs["images"] = self.render()
        return obs

    def step(self, action: np.ndarray) -> None:
        action = np.asarray(action, dtype=np.float64).reshape(-1)
        if action.shape != (self.action_dim,):
            raise ValueError(f"LIBERO actions are [{self.action_dim}], got shape {action.shape}")
        self._raw_obs, _, _, _ = self._env.step(np.clip(action, -1.0, 1.0))
        self._steps += 1
        self._success = self._success or bool(self._env.check_success())

    def success(self) -> bool:
        return self._success

    def done(self) -> bool:
        return self._success or self._steps >= self.max_steps

    def close(self) -> None:
        env, self._env = getattr(self, "_env", None), None
        if env is not None:
            env.close()

    # --- observation pieces -------------------------------------------------------------------------------------
    @property
    def steps(self) -> int:
        return self._steps

    def state(self) -> np.ndarray:
        """float32 [8]: eef_pos, axis-angle(eef_quat), gripper_qpos."""
        o = self._raw_obs
        return np.concatenate([o["robot0_eef_pos"], quat2axisangle(o["robot0_eef_quat"]),
                               o["robot0_gripper_qpos"]]).astype(np.float32)

    def render_raw(self, camera: str, size: int | None = None) -> np.ndarray:
        """uint8 [size, size, 3] as LIBERO renders it (upside down) for a protocol camera name."""
        if not self._can_render:
            raise RuntimeError("this LiberoEnv was built with render=False")
        size = size or self.render_size
        if self.fast_render:  # the table's reflection renders the scene a second time
            import mujoco

            self._env.sim._render_context_offscreen.scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        return self._env.sim.render(camera_name=CAMERAS[camera], width=size, height=size)[..., :3]

    def render(self) -> dict[str, np.ndarray]:
        """{camera: uint8 [H, W, 3]} upright, at image_size."""
        h, w = self.image_size
        return {cam: np.ascontiguousarray(resize_with_pad(rotate_180(self.render_raw(cam)), h, w))
                for cam in self.cameras}

    def camera_projection(self, camera: str) -> np.ndarray:
        """[3, 4] the camera's calibration: world point (homogeneous) -> pixel (u right, v down) of the upright
        image at image_size, as a calibrated real camera declares it (MuJoCo's pinhole: fovy, pose; its camera looks
        along -z with y up, and the upright image is the render mirrored left-right)."""
        m, d = self.raw.sim.model, self.raw.sim.data
        cid = m.camera_name2id(CAMERAS[camera])
        return pinhole(m.cam_fovy[cid], d.cam_xpos[cid], d.cam_xmat[cid], self.image_size, mirrored=True)

    def view(self, size: int) -> dict[str, np.ndarray]:
        return {cam: np.ascontiguousarray(rotate_180(self.render_raw(cam, size))) for cam in self.cameras}

    def calibration(self) -> dict[str, np.ndarray]:
        """The first camera (agentview) stays put; the wrist camera moves with the hand."""
        return {"image": self.camera_projection("image")} if "image" in self.cameras else {}

    # --- privileged state for experts ---------------------------------------------------------------------------
    @property
    def raw(self):
        """The robosuite environment (LIBERO's problem class)."""
        return self._env.env

    def goal(self) -> list[tuple[str, ...]]:
        """The bddl goal as predicates, e.g. [("on", "akita_black_bowl_1", "plate_1")]."""
        return [tuple(str(x) for x in g) for g in self.raw.parsed_problem["goal_state"]]

    def eef_pos(self) -> np.ndarray:
        return np.array(self._raw_obs["robot0_eef_pos"], dtype=np.float64)

    def eef_mat(self) -> np.ndarray:
        """[3, 3] world orientation of the hand (fingers close along its y axis, point along its z axis)."""
        sim = self.raw.sim
        return np.array(sim.data.body_xmat[sim.model.body_name2id("robot0_right_hand")]).reshape(3, 3)

    def robot_base(self) -> np.ndarray:
        sim = self.raw.sim
        return np.array(sim.data.body_xpos[sim.model.body_name2id("robot0_base")])

    def gripper_qpos(self) -> np.ndarray:
        return np.array(self._raw_obs["robot0_gripper_qpos"], dtype=np.float64)

    def is_site(self, name: str) -> bool:
        return name in self.raw.object_sites_dict

    def body_pose(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """(position [3], rotation [3, 3]) of an object or fixture's root body, or of a region site."""
        sim, raw = self.raw.sim, self.raw
        if self.is_site(name):
            sid = sim.model.site_name2id(name)
            return np.array(sim.data.site_xpos[sid]), np.array(sim.data.site_xmat[sid]).reshape(3, 3)
        bid = raw.obj_body_id[name]
        return np.array(sim.data.body_xpos[bid]), np.array(sim.data.body_xmat[bid]).reshape(3, 3)

    def site_half_size(self, name: str) -> np.ndarray:
        sim = self.raw.sim
        return np.array(sim.model.site_size[sim.model.site_name2id(name)])

    def collision_boxes(self, name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The collision geoms of an object/fixture (its body subtree) as world boxes: centers [G, 3],
        rotations [G, 3, 3] (box axes as columns), half sizes [G, 3]."""
        sim = self.raw.sim
        m, d = sim.model, sim.data
        root = self.raw.obj_body_id[name]
        bodies = np.zeros(m.nbody, dtype=bool)
        for b in range(m.nbody):  # bodies are ordered parents first
            bodies[b] = b == root or (b > root and bodies[m.body_parentid[b]])
        geoms = [g for g in np.flatnonzero(bodies[m.geom_bodyid])
                 if m.geom_contype[g] != 0 or m.geom_conaffinity[g] != 0]
        if not geoms:
            raise ValueError(f"{name} has no collision geoms")
        rots = np.array([d.geom_xmat[g].reshape(3, 3) for g in geoms])
        centers = np.array([d.geom_xpos[g] for g in geoms]) + np.einsum("gij,gj->gi", rots, m.geom_aabb[geoms, :3])
        return centers, rots, np.array(m.geom_aabb[geoms, 3:])

    def collision_points(self, name: str) -> np.ndarray:
        """[N, 3] world corners of the collision geoms' boxes of an object/fixture."""
        centers, rots, halves = self.collision_boxes(name)
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
        corners = centers[:, None, :] + np.einsum("gij,kgj->gki", rots, signs[:, None, :] * halves[None])
        return corners.reshape(-1, 3)

    # --- simulator labels (contextflow-collect --labels): training-only supervision -----------------------------
    def target_and_destination(self) -> tuple[str, str]:
        """The first goal predicate's object and the thing it goes on/in (a region site's owner for a site)."""
        _, obj, dest = self.goal()[0][:3]
        if self.is_site(dest):
            dest = next((n for n in self.things() if dest.startswith(n + "_")), dest)
        return obj, dest

    def labels(self) -> dict[str, np.ndarray]:
        """Per frame: the target object's and the destination's positions relative to the hand (world frame, m),
        float32 [3] each, and per camera the role of every pixel (SEG_ROLES), uint8 [H, W], upright at image_size
        like the images (rendered at that size: a square render resized to a square samples the same centers)."""
        obj, dest = self.target_and_destination()
        hand = self.eef_pos()
        out = {"target_pos": (self.body_pose(obj)[0] - hand).astype(np.float32),
               "destination_pos": (self.body_pose(dest)[0] - hand).astype(np.float32)}
        h, w = self.image_size
        if h != w:
            raise ValueError(f"segmentation labels need square images, got image_size {self.image_size}")
        roles = self._roles()
        for cam, name in CAMERAS.items():
            seg = self._env.sim.render(camera_name=name, width=w, height=h, segmentation=True)
            ids = np.where(seg[..., 0] == _MJOBJ_GEOM, seg[..., 1], -1)
            role = np.where(ids >= 0, roles[ids], SEG_BACKGROUND).astype(np.uint8)
            out[f"seg.{cam}"] = np.ascontiguousarray(rotate_180(role[..., None])[..., 0])
        return out

    def _roles(self) -> np.ndarray:
        if self._geom_roles is None:
            m = self.raw.sim.model
            obj, dest = self.target_and_destination()
            owner = np.full(m.nbody, -1)  # body -> root body of the object/fixture it belongs to
            roots = {int(b): name for name, b in self.raw.obj_body_id.items()}
            role_of_root = {b: SEG_TARGET if n == obj else SEG_DESTINATION if n == dest else SEG_OTHER
                            for b, n in roots.items()}
            body_roles = np.full(m.nbody, SEG_BACKGROUND, dtype=np.uint8)
            for b in range(m.nbody):  # parents come first
                owner[b] = b if b in roots else owner[m.body_parentid[b]] if b else -1
                name = m.body(b).name
                if owner[b] >= 0:
                    body_roles[b] = role_of_root[owner[b]]
                elif name.startswith(("robot", "gripper", "mount")):
                    body_roles[b] = SEG_ROBOT
            self._geom_roles = body_roles[m.geom_bodyid]
        return self._geom_roles

    def things(self) -> list[str]:
        """Every object and fixture by name (what region sites and goals refer to)."""
        return [*self.raw.objects_dict, *self.raw.fixtures_dict]
