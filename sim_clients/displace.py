"""Moving a task's objects away from where a layout puts them (`contextflow-eval --move-target CM`, `--move-destination
CM`; `contextflow-collect` likewise, with distance ranges).

LIBERO's init states and its bddl-region layouts move each object only 1-2 cm, so a policy that replays the demo's
path in absolute coordinates passes them. Moving the target object (or the destination) by a set distance after the
reset separates a policy that looks from one that replays. The demo still comes from an unmoved layout: the caller
sets `env.move` only for the trials.

A move is seeded per (seed, task, episode): the direction is uniform on the circle (the distance uniform in the
given range); a placement is kept when, for every moved body,
- its xy box stays inside the placement region: the box around every movable
  object's footprint in this layout widened by MARGIN_M (where LIBERO itself places things), inside the table's top
  where the scene has a table, and within the arm's horizontal reach from the robot's base (REACH_M);
- its centre is at least CLEARANCE_M from every other object's and its footprint (the convex hull of its collision
  geometry seen from above) GAP_M clear of every other object's and fixture's;
- it stays inside the first camera's view (LIBERO's agentview; VIEW_MARGIN): a policy sees the scene through its
  cameras only, and an object moved out of the picture cannot be found.
Otherwise another direction (and distance) is drawn, up to ATTEMPTS times; a layout where none fits raises
`Unplaceable`, and the evaluation reports that trial as not run (LIBERO-Spatial's bowl next to the plate sits at the
view's edge between the plate and the other bowl: 8 of its first 20 init states take no 10 cm move). An object resting on another (the bowl
"on the cookie box") moves with what it rests on, so the prompt's description of the scene stays true. Then the
scene settles (the caller steps the do-nothing action) and `Moved` reports what moved where.
"""

from __future__ import annotations

import argparse
import zlib
from dataclasses import dataclass, field

import numpy as np

CLEARANCE_M = 0.07  # centre to centre, from every object not moved along
GAP_M = 0.01  # footprint to footprint
MARGIN_M = 0.08  # the placement region: movable objects' footprints in this layout, widened by this
TABLE_EDGE_M = 0.03  # footprints stay this far inside the table's top
REACH_M = (0.30, 0.85)  # horizontal distance from the robot's base to an object the expert still grasps
ATTEMPTS = 64
VIEW_MARGIN = 0.0  # of the first camera's image: a moved object stays this far inside its borders
_MJJNT_FREE = 0  # mujoco.mjtJoint.mjJNT_FREE


class Unplaceable(RuntimeError):
    """No placement of the asked distance fits this layout (the episode is reported and not run)."""


def parse_range(text: str | float | None) -> tuple[float, float]:
    """`"10"` -> (10, 10); `"0:15"` -> (0, 15) (cm; a range draws the distance uniformly per episode)."""
    if text is None or text == "":
        return (0.0, 0.0)
    try:
        parts = [float(p) for p in str(text).split(":")]
    except ValueError:
        parts = []
    if len(parts) == 1:
        parts *= 2
    lo, hi = parts if len(parts) == 2 else (np.nan, np.nan)
    if not (np.isfinite(lo) and np.isfinite(hi) and 0 <= lo <= hi <= 50):
        raise ValueError(f"expected a distance in cm (e.g. 10) or a range LO:HI with 0 <= LO <= HI <= 50, got {text!r}")
    return (lo, hi)


@dataclass(frozen=True)
class Move:
    """How far to move the task's target object and its destination (cm; (lo, hi) draws uniformly, lo == hi: exact),
    seeded per episode by (seed, task, episode index)."""

    target_cm: tuple[float, float] = (0.0, 0.0)
    destination_cm: tuple[float, float] = (0.0, 0.0)
    seed: int = 0

    @property
    def active(self) -> bool:
        return self.target_cm[1] > 0 or self.destination_cm[1] > 0

    def describe(self) -> str:
        def one(r: tuple[float, float]) -> str:
            return f"{r[0]:g}" if r[0] == r[1] else f"{r[0]:g}-{r[1]:g}"

        parts = [f"{what} moved {one(r)} cm" for what, r in (("target", self.target_cm),
                                                              ("destination", self.destination_cm)) if r[1] > 0]
        return ", ".join(parts) + f" (move seed {self.seed})" if parts else "no objects moved"


@dataclass
class Moved:
    """What one episode's move did: per role the bodies moved, the asked shift (m, world xy), the direction (degrees)
    and the attempts it took; after settling, where the role's object ended relative to where it started."""

    shifts: dict[str, list[float]] = field(default_factory=dict)  # role -> [dx, dy] asked
    bodies: dict[str, list[str]] = field(default_factory=dict)
    attempts: dict[str, int] = field(default_factory=dict)
    settled: dict[str, list[float]] = field(default_factory=dict)  # role -> [dx, dy, dz] after settling
    start: dict[str, np.ndarray] = field(default_factory=dict)  # role -> the object's position before the move

    def as_dict(self) -> dict:
        cm = lambda v: [round(100 * float(x), 2) for x in v]  # noqa: E731
        return {role: {"shift_cm": cm(self.shifts[role]),
                       "distance_cm": round(100 * float(np.hypot(*self.shifts[role])), 2),
                       "direction_deg": round(float(np.degrees(np.arctan2(self.shifts[role][1],
                                                                          self.shifts[role][0]))), 1),
                       "settled_cm": cm(self.settled.get(role, [np.nan] * 3)),
                       "bodies": self.bodies[role], "attempts": self.attempts[role]}
                for role in self.shifts}


def _hull(points: np.ndarray) -> np.ndarray:
    """The convex hull [K, 2] of xy points, counter-clockwise (Andrew's monotone chain)."""
    pts = sorted(set(map(tuple, np.round(points, 6))))
    if len(pts) < 3:
        return np.array(pts)

    def half(seq):
        out: list = []
        for p in seq:
            while len(out) >= 2 and np.cross(np.subtract(out[-1], out[-2]), np.subtract(p, out[-2])) <= 0:
                out.pop()
            out.append(p)
        return out[:-1]

    return np.array(half(pts) + half(pts[::-1]))


def _gap(a: np.ndarray, b: np.ndarray) -> float:
    """Horizontal clearance between two convex footprints [K, 2] (negative: they overlap): the widest separation
    along the edge normals of either (separating axes; for round things a near-exact distance)."""
    best = -np.inf
    for poly in (a, b):
        edges = np.roll(poly, -1, axis=0) - poly
        normals = np.stack([edges[:, 1], -edges[:, 0]], 1)
        normals /= np.linalg.norm(normals, axis=1, keepdims=True) + 1e-12
        pa, pb = a @ normals.T, b @ normals.T  # [Ka, E], [Kb, E]
        sep = np.maximum(pb.min(0) - pa.max(0), pa.min(0) - pb.max(0))
        best = max(best, float(sep.max()))
    return best


class Placer:
    """The geometry of one reset layout: boxes of every body, the placement region, the robot's base."""

    def __init__(self, env) -> None:
        raw = env.raw
        self.objects = list(raw.objects_dict)
        self.fixtures = [f for f in raw.fixtures_dict if f in raw.obj_body_id]
        points = {n: env.collision_points(n) for n in self.objects + self.fixtures}  # [N, 3] each, once
        self.hull = {n: _hull(p[:, :2]) for n, p in points.items()}
        self.box = {n: np.stack([h.min(0), h.max(0)]) for n, h in self.hull.items()}  # (min xy, max xy)
        self.z_range = {n: (p[:, 2].min(), p[:, 2].max()) for n, p in points.items()}
        self.center = {n: env.body_pose(n)[0] for n in self.objects + self.fixtures}
        boxes = np.stack([self.box[n] for n in self.objects])
        self.region = np.stack([boxes[:, 0].min(0) - MARGIN_M, boxes[:, 1].max(0) + MARGIN_M])
        size, offset = getattr(raw, "table_full_size", None), getattr(raw, "table_offset", None)
        if size is not None and offset is not None:
            half = np.asarray(size[:2]) / 2 - TABLE_EDGE_M
            self.region = np.stack([np.maximum(self.region[0], offset[:2] - half),
                                    np.minimum(self.region[1], offset[:2] + half)])
        self.base = env.robot_base()[:2]
        # the first camera (LIBERO's agentview) must still see what moved: a policy has nothing else to find it by
        self.view = env.camera_projection(env.cameras[0]) if hasattr(env, "camera_projection") else None
        self.view_size = tuple(getattr(env, "image_size", (0, 0)))

    def group(self, name: str) -> list[str]:
        """The body and every object it rests on (its xy centre over their box, its bottom near their top)."""
        bottom = self.z_range[name][0]
        out = [name]
        for other in self.objects:
            if other == name:
                continue
            box, top = self.box[other], self.z_range[other][1]
            inside = np.all(self.center[name][:2] >= box[0]) and np.all(self.center[name][:2] <= box[1])
            if inside and abs(bottom - top) < 0.02:
                out.append(other)
        return out

    def fits(self, bodies: list[str], shift: np.ndarray) -> bool:
        for n in bodies:
            box = self.box[n] + shift
            if np.any(box[0] < self.region[0]) or np.any(box[1] > self.region[1]):
                return False
            reach = np.linalg.norm(self.center[n][:2] + shift - self.base)
            if not REACH_M[0] <= reach <= REACH_M[1] or not self.in_view(n, box):
                return False
            for other in self.objects + self.fixtures:
                if other in bodies:
                    continue
                near = other in self.objects and np.linalg.norm(self.center[n][:2] + shift
                                                                - self.center[other][:2]) < CLEARANCE_M
                if near or _gap(self.hull[n] + shift, self.hull[other]) < GAP_M:
                    return False
        return True

    def in_view(self, name: str, box: np.ndarray) -> bool:
        """Every corner of the body's box (its xy box over its height) inside the first camera's image, with a
        margin of VIEW_MARGIN of the image."""
        if self.view is None:
            return True
        corners = np.array([[x, y, z] for x in box[:, 0] for y in box[:, 1] for z in self.z_range[name]])
        h = corners @ self.view[:, :3].T + self.view[:, 3]
        uv = h[:, :2] / h[:, 2:3]
        size = np.array(self.view_size[::-1], dtype=float)  # (W, H)
        return bool(np.all(uv >= VIEW_MARGIN * size) and np.all(uv <= (1 - VIEW_MARGIN) * size))

    def commit(self, bodies: list[str], shift: np.ndarray) -> None:
        """Record the bodies' new boxes, so a second role's placement keeps clear of them."""
        for n in bodies:
            self.box[n] = self.box[n] + shift
            self.hull[n] = self.hull[n] + shift
            self.center[n] = self.center[n] + np.array([*shift, 0.0])


def _free_joint(env, name: str) -> tuple[int, int]:
    """(qpos address, dof address) of the free joint that carries an object's root body."""
    m = env.raw.sim.model
    body = env.raw.obj_body_id[name]
    for j in range(m.njnt):
        if m.jnt_type[j] == _MJJNT_FREE and m.jnt_bodyid[j] == body:
            return int(m.jnt_qposadr[j]), int(m.jnt_dofadr[j])
    raise ValueError(f"{name} has no free joint: it cannot be moved")


def place(env, move: Move, task: str, episode_index: int) -> Moved:
    """Move the target and/or destination of `env`'s current layout (positions only; the caller settles and then
    calls `settled`). Raises Unplaceable when no placement fits in ATTEMPTS draws."""
    rng = np.random.default_rng([int(move.seed), zlib.crc32(task.encode()), int(episode_index), 0x6D6F7665])
    target, destination = env.target_and_destination()
    placer = Placer(env)
    sim = env.raw.sim
    moved = Moved()
    # the destination first: the target's placement then keeps clear of where the destination went
    for role, name, (lo, hi) in (("destination", destination, move.destination_cm), ("target", target, move.target_cm)):
        if hi <= 0:
            continue
        bodies = placer.group(name)
        for attempt in range(1, ATTEMPTS + 1):
            angle, dist = rng.uniform(0, 2 * np.pi), rng.uniform(lo, hi) / 100.0
            shift = dist * np.array([np.cos(angle), np.sin(angle)])
            if placer.fits(bodies, shift):
                break
        else:
            raise Unplaceable(f"could not move the {role} {name} by {lo:g}-{hi:g} cm in {ATTEMPTS} directions "
                               f"(episode {episode_index}): no collision-free placement in reach")
        for n in bodies:
            qpos, dof = _free_joint(env, n)
            sim.data.qpos[qpos:qpos + 2] += shift
            sim.data.qvel[dof:dof + 6] = 0.0
        placer.commit(bodies, shift)
        moved.shifts[role], moved.bodies[role], moved.attempts[role] = shift.tolist(), bodies, attempt
    sim.forward()
    moved.start = {role: env.body_pose(name)[0] - np.array([*moved.shifts[role], 0.0])
                   for role, name in (("target", target), ("destination", destination)) if role in moved.shifts}
    return moved


def settled(env, moved: Moved) -> Moved:
    """After the scene settled: where each moved role's object is relative to where the layout had it."""
    target, destination = env.target_and_destination()
    for role, name in (("target", target), ("destination", destination)):
        if role in moved.shifts:
            moved.settled[role] = (env.body_pose(name)[0] - moved.start[role]).tolist()
    return moved


def _cm_arg(text: str) -> tuple[float, float]:
    try:
        return parse_range(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def add_move_args(p: argparse.ArgumentParser, where: str) -> None:
    """--move-target, --move-destination, --move-seed (contextflow-eval and contextflow-collect)."""
    p.add_argument("--move-target", type=_cm_arg, default=(0.0, 0.0), metavar="CM[:HI]",
                   help=f"move the task's object this far (cm; LO:HI draws per episode) in {where}; LIBERO only")
    p.add_argument("--move-destination", type=_cm_arg, default=(0.0, 0.0), metavar="CM[:HI]",
                   help="move the task's destination (the basket, the plate) likewise")
    p.add_argument("--move-seed", type=int, help="seeds the directions per (task, episode) (default: --seed)")


def move_from_args(args: argparse.Namespace, seed: int) -> Move | None:
    move = Move(args.move_target, args.move_destination, seed if args.move_seed is None else args.move_seed)
    return move if move.active else None


def describe_move(move: Move | None) -> str | None:
    return move.describe() if move is not None else None


def use_move(env, move: Move | None, sim: str) -> None:
    """Set `env.move` (a driver that cannot move objects refuses a move, naming the flag)."""
    if move is None:
        return
    if not hasattr(env, "move"):
        raise ValueError(f"--move-target/--move-destination: the {sim} driver does not move objects (LIBERO does)")
    env.move = move
