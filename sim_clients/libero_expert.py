"""Scripted LIBERO pick-and-place expert: reads object poses from the sim and drives the OSC_POSE controller.

The task comes from the bddl goal, not from hand-written tables: each goal predicate `(On obj target)` or
`(In obj region)` is one pick-and-place. The expert computes, from the collision geometry in the sim state:

- a grasp: top-down, fingers closing across the object's narrower horizontal side at its footprint center; bowls
  (too wide for the Panda's 8 cm) are grasped by the rim nearest the robot, fingers closing radially. Alternative
  grasps (the rim at other angles; a box grasped off-center or turned) are scored by how far the open gripper
  (its fingers and hand as boxes) stays from the other objects' collision boxes, and the first with room wins;
- a place: the held object's center over the target (an object's center, or a region site's center), lowered until
  its bottom is just above the target's top (an object) or the region's floor/rim, then released.

It moves through waypoints (hover, descend, close, lift, carry, lower, open, retreat) with a proportional
controller on position and orientation, re-reading the object's pose while carrying (so slip in the grasp is
corrected); a waypoint whose error stops shrinking counts as reached (something is in the way). A grasp that
missed or dropped the object (it did not rise with the hand, or moved in it) is retried with the next candidate. Per-episode variation: the rng jitters hover/lift heights, grasp offsets and speed, and adds small
Gaussian noise to the executed actions; `label` keeps the clean command, which collection records (DART-style:
the noise widens the visited states, the labels stay clean). Everything here is a policy knob with its default in `ExpertConfig`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .base import Expert
from .libero import LiberoEnv

DOWN = np.diag([1.0, -1.0, -1.0])  # hand orientation pointing down, fingers closing along world y
POS_SCALE, ROT_SCALE = 0.05, 0.5  # OSC_POSE: an action of 1 asks for 5 cm / 0.5 rad


@dataclass
class ExpertConfig:
    hover: float = 0.10  # m above the grasp point before descending
    approach: float = 0.03  # m above the grasp point where the descent slows down
    grasp_depth: float = 0.03  # m below an object's top where the fingers close (less for flat objects)
    lift: float = 0.06  # m of clearance over everything between pick and place while carrying
    release_gap: float = -0.005  # m between the held object's bottom and the surface it is released over (< 0:
    # lowered onto it until it stops, so a tilted, rim-held bowl lands before it is let go)
    rim_inset: float = 0.012  # m inward from a bowl's outer radius where the rim is grasped
    max_grasp_width: float = 0.065  # m: widest side the open fingers (8 cm apart) close across
    finger_width: float = 0.012  # m half width of a finger (across the closing direction)
    finger_clearance: float = 0.008  # m of room the open gripper wants around it at the grasp
    gain: float = 1.0  # proportional gain (action units per 5 cm of error)
    max_speed: float = 1.0  # action clip for translation while moving freely
    slow_speed: float = 0.5  # action clip near the object
    tol: float = 0.008  # m: a waypoint counts as reached
    close_steps: int = 12  # steps with the gripper closing before lifting
    open_steps: int = 10
    action_noise: float = 0.03  # std of Gaussian noise on the executed translation/rotation actions
    jitter: float = 0.2  # relative jitter of heights and speeds per episode
    grasp_jitter: float = 0.004  # m std of the grasp point in the horizontal plane
    waypoint_timeout: int = 80  # steps before giving up on a waypoint (the episode then just runs out)
    fingertip_clearance: float = 0.016  # m: the grip site sits this far above the fingertips' lowest point (+ margin)
    stall_steps: int = 10  # a waypoint counts as reached when its error stopped shrinking for this many steps
    stall_progress: float = 0.002  # m: ... by this much
    max_retries: int = 2  # re-grasps after a miss or a drop
    min_lift: float = 0.25  # the object's bottom must rise by this fraction of the hand's lift, else it missed
    slip_tolerance: float = 0.035  # m the object may move in the hand while carried before it counts as dropped


def _box_points(center, half, n=(3, 3, 3)) -> np.ndarray:
    axes = [np.linspace(c - h, c + h, k) for c, h, k in zip(center, half, n)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)


# The open Panda gripper's collision boxes around the grip site, in a frame of (across the fingers, along the
# closing direction, world up), measured from robosuite's model: two fingers and the hand above them.
GRIPPER_POINTS = np.concatenate([
    _box_points((0.0, -0.05, 0.018), (0.012, 0.018, 0.031)),
    _box_points((0.0, 0.05, 0.018), (0.012, 0.018, 0.031)),
    _box_points((0.004, 0.0, 0.075), (0.034, 0.104, 0.051), (3, 7, 3)),
])


def _rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _axis_angle(rot: np.ndarray) -> np.ndarray:
    """Rotation matrix -> axis-angle vector (3)."""
    cos = np.clip((np.trace(rot) - 1.0) / 2.0, -1.0, 1.0)
    angle = np.arccos(cos)
    if angle < 1e-6:
        return np.zeros(3)
    axis = np.array([rot[2, 1] - rot[1, 2], rot[0, 2] - rot[2, 0], rot[1, 0] - rot[0, 1]])
    if np.sin(angle) < 1e-4:  # near 180°: take the axis from the symmetric part
        sym = (rot + np.eye(3)) / 2.0
        axis = np.sqrt(np.clip(np.diag(sym), 0.0, None))
        i = int(np.argmax(axis))
        axis = sym[i] / np.sqrt(max(sym[i, i], 1e-12))
        return axis * angle
    return axis / (2.0 * np.sin(angle)) * angle


def _yaw_for_closing(direction: np.ndarray) -> float:
    """Hand yaw about world z so the fingers close along a horizontal direction (symmetric: within ±90°)."""
    # At yaw 0 the closing axis is world y; yaw ψ turns it to (−sin ψ, cos ψ).
    yaw = float(np.arctan2(-direction[0], direction[1]))
    return (yaw + np.pi / 2) % np.pi - np.pi / 2


@dataclass
class Footprint:
    center: np.ndarray  # [3] center of the horizontal footprint at mid height
    top: float
    bottom: float
    axes: np.ndarray  # [2, 2] horizontal unit axes, narrower first
    half: np.ndarray  # [2] half extents along axes


def footprint(env: LiberoEnv, name: str) -> Footprint:
    """Oriented horizontal extent of an object's collision geometry (from its own frame's horizontal axes)."""
    points = env.collision_points(name)
    _, rot = env.body_pose(name)
    # the two body axes most horizontal span the footprint
    tilt = np.abs(rot[2, :])
    ax_idx = np.argsort(tilt)[:2]
    axes = []
    for i in ax_idx:
        a = rot[:2, i].copy()
        axes.append(a / max(np.linalg.norm(a), 1e-9))
    axes = np.array(axes)
    proj = points[:, :2] @ axes.T  # [N, 2]
    lo, hi = proj.min(0), proj.max(0)
    mid = (lo + hi) / 2
    half = (hi - lo) / 2
    order = np.argsort(half)
    center_xy = mid @ axes
    z_lo, z_hi = points[:, 2].min(), points[:, 2].max()
    return Footprint(np.array([*center_xy, (z_lo + z_hi) / 2]), float(z_hi), float(z_lo), axes[order], half[order])


class LiberoPickPlaceExpert(Expert):
    """Solves LIBERO tasks whose bddl goal is a list of (On|In obj target) predicates."""

    PREDICATES = ("on", "in")

    def __init__(self, config: ExpertConfig | None = None):
        self.cfg = config or ExpertConfig()

    @classmethod
    def supports(cls, env: LiberoEnv) -> bool:
        return all(len(g) == 3 and g[0] in cls.PREDICATES for g in env.goal())

    # --- planning ---------------------------------------------------------------------------------------------
    def reset(self, env: LiberoEnv, rng: np.random.Generator) -> None:
        if not self.supports(env):
            raise ValueError(f"no scripted expert for goal {env.goal()} (only On/In pick-and-place)")
        self.rng = rng
        j = lambda x: x * (1.0 + self.cfg.jitter * rng.uniform(-1, 1))  # noqa: E731
        self.hover, self.lift = j(self.cfg.hover), j(self.cfg.lift)
        self.speed = j(self.cfg.max_speed)
        self.goals = list(env.goal())
        self.plan: list[tuple[str, dict]] = []
        for _, obj, target in self.goals:
            self.plan += [("pick", {"obj": obj}), ("place", {"obj": obj, "target": target})]
        self.stage = 0
        self.retries: dict[str, int] = {}  # object -> re-grasps so far
        self.grasp_offset, self.grasp_bottom, self.grasp_height = None, -np.inf, 0.0
        self.waypoints: list[dict] = []
        self.wp_steps = 0
        self.best, self.best_step = np.inf, 0
        self.gripper = -1.0

    def _grasp(self, env: LiberoEnv, obj: str) -> tuple[np.ndarray, float]:
        """Grasp point [3] of the grip site and hand yaw: the first candidate (in order of preference) whose open
        gripper clears every other thing by `finger_clearance`, else the preferred one; re-grasps take the next."""
        fp = footprint(env, obj)
        height = fp.top - fp.bottom
        jitter = self.rng.normal(0, self.cfg.grasp_jitter, 2)
        candidates = []  # (xy, closing direction), in order of preference
        if "bowl" in obj:  # the rim nearest the robot first, then around it; fingers close radially
            radius = float(fp.half.max())
            toward = env.robot_base()[:2] - fp.center[:2]
            base = np.arctan2(toward[1], toward[0])
            for turn in np.radians([0, 30, -30, 60, -60, 90, -90]):
                u = np.array([np.cos(base + turn), np.sin(base + turn)])
                candidates.append((fp.center[:2] + u * (radius - self.cfg.rim_inset), u))
            z = fp.top - min(0.02, height * 0.4)
            jitter *= 0.5
        else:  # fingers across the narrow side (turned a little, or across the wide side, if that fits)
            room = max(fp.half[1] - self.cfg.finger_width, 0.0)
            for turn in np.radians([0, 20, -20, 35, -35, 90]):
                close = np.cos(turn) * fp.axes[0] + np.sin(turn) * fp.axes[1]
                width = 2 * (fp.half[0] * abs(np.cos(turn)) + fp.half[1] * abs(np.sin(turn)))
                if width > self.cfg.max_grasp_width:
                    continue
                for shift in (0.0, 0.5, -0.5, 1.0, -1.0):
                    candidates.append((fp.center[:2] + fp.axes[1] * shift * room * abs(np.cos(turn)), close))
            if not candidates:  # wider than the open fingers every way: try across the narrow side anyway
                candidates.append((fp.center[:2].copy(), fp.axes[0]))
            # never lower than the fingertips allow over what the object stands on
            z = max(fp.top - min(self.cfg.grasp_depth, height * 0.5), fp.bottom + self.cfg.fingertip_clearance)
        obstacles = self._obstacles(env, obj)
        scores = [self._clearance(obstacles, np.array([*xy, z]), close) for xy, close in candidates]
        ok = [i for i, c in enumerate(scores) if c >= self.cfg.finger_clearance]
        # none clear: the roomiest if it has some room, else the preferred one (the gripper model is a coarse set
        # of boxes, and a container's walls leave no candidate clear); re-grasps go on by room
        by_room = [int(i) for i in np.argsort(scores)[::-1]]
        first = by_room[0] if scores[by_room[0]] >= self.cfg.finger_clearance / 2 else 0
        ranked = ok + [first] + [i for i in by_room if i not in ok and i != first]
        best = ranked[min(self.retries.get(obj, 0), len(ranked) - 1)]  # a re-grasp tries the next candidate
        xy, close = candidates[best]
        # per-episode variation, unless it would bring the gripper closer to something than allowed
        if self._clearance(obstacles, np.array([*(xy + jitter), z]), close) >= min(scores[best],
                                                                                   self.cfg.finger_clearance):
            xy = xy + jitter
        return np.array([*xy, z]), _yaw_for_closing(close)

    @staticmethod
    def _obstacles(env: LiberoEnv, obj: str):
        """Collision boxes of everything but obj and what it stands in: a box holding obj's center is a concave
        container's bounding box (a drawer, a basket) whose inside is free, not an obstacle."""
        boxes = [env.collision_boxes(n) for n in env.things() if n != obj and "table" not in n and "floor" not in n]
        if not boxes:
            return None
        centers, rots, halves = (np.concatenate(parts) for parts in zip(*boxes))
        inside = np.abs(np.einsum("gji,gj->gi", rots, footprint(env, obj).center - centers)) <= halves
        keep = ~inside.all(axis=1)
        return centers[keep], rots[keep], halves[keep]

    def _clearance(self, obstacles, grasp: np.ndarray, close: np.ndarray) -> float:
        """Smallest distance from the open gripper at the grasp (fingers and hand, sampled as points) to any
        obstacle box."""
        if obstacles is None:
            return np.inf
        centers, rots, halves = obstacles
        frame = np.array([[-close[1], close[0], 0.0], [close[0], close[1], 0.0], [0.0, 0.0, 1.0]]).T
        points = grasp + GRIPPER_POINTS @ frame.T  # [P, 3]
        local = np.einsum("gji,pgj->pgi", rots, points[:, None, :] - centers[None])  # [P, G, 3]
        gaps = np.linalg.norm(np.maximum(np.abs(local) - halves[None], 0.0), axis=-1)
        return float(gaps.min())

    def _expand(self, env: LiberoEnv, kind: str, args: dict) -> list[dict]:
        cfg = self.cfg
        eef = env.eef_pos()
        if kind == "pick":
            grasp, yaw = self._grasp(env, args["obj"])
            rot = _rot_z(yaw) @ DOWN
            above = grasp + [0, 0, self.hover]
            clear = max(eef[2], above[2])
            return [
                {"pos": np.array([*eef[:2], clear]), "rot": rot, "grip": -1.0, "tol": 0.02},
                {"pos": np.array([*grasp[:2], clear]), "rot": rot, "grip": -1.0, "tol": 0.012},
                {"pos": grasp + [0, 0, cfg.approach], "rot": rot, "grip": -1.0, "tol": 0.01},  # fast down
                {"pos": grasp, "rot": rot, "grip": -1.0, "speed": cfg.slow_speed},  # the last cm slowly
                {"hold": cfg.close_steps, "grip": 1.0, "grasped": args["obj"]},
            ]
        obj, target = args["obj"], args["target"]
        fp_obj = footprint(env, obj)
        hang = eef[2] - fp_obj.bottom  # grip site height over the held object's bottom
        if env.is_site(target):  # a region: release over its center, above its container's rim
            site_pos, _ = env.body_pose(target)
            half = env.site_half_size(target)
            parent = next((n for n in env.raw.objects_dict if target.startswith(n + "_")), None)
            surface = footprint(env, parent).top if parent else site_pos[2] + half[2]
            goal_xy = site_pos[:2]
        else:
            fp_t = footprint(env, target)
            surface, goal_xy = fp_t.top, fp_t.center[:2]
        carry_z = max(eef[2] + self.lift, surface + hang + self.lift,
                      max(footprint(env, n).top for n in env.raw.objects_dict if n != obj) + hang + 0.02)
        rot = env.eef_mat()
        rot = _rot_z(np.arctan2(rot[1, 0], rot[0, 0])) @ DOWN  # keep the yaw of the grasp
        release_z = surface + hang + cfg.release_gap
        return [
            {"pos": np.array([*eef[:2], carry_z]), "rot": rot, "grip": 1.0, "tol": 0.02},
            {"pos": np.array([*goal_xy, carry_z]), "rot": rot, "grip": 1.0, "track": obj, "tol": 0.02},
            {"pos": np.array([*goal_xy, release_z]), "rot": rot, "grip": 1.0, "track": obj,
             "speed": cfg.slow_speed},
            {"hold": cfg.open_steps, "grip": -1.0},
            {"pos": np.array([*goal_xy, release_z + self.hover]), "rot": rot, "grip": -1.0, "tol": 0.02},
        ]

    # --- acting -----------------------------------------------------------------------------------------------
    def act(self, env: LiberoEnv) -> np.ndarray:
        self.label = None  # set below where noise is added; otherwise the executed action is the label
        while not self.waypoints:
            if self.stage >= len(self.plan):
                return np.array([0, 0, 0, 0, 0, 0, self.gripper], dtype=np.float32)
            kind, args = self.plan[self.stage]
            self.stage += 1
            self.waypoints = self._expand(env, kind, args)
            self.wp_steps, self.best, self.best_step = 0, np.inf, 0
        wp = self.waypoints[0]
        self.wp_steps += 1
        self.gripper = wp["grip"]
        action = np.zeros(7)
        action[6] = self.gripper
        if "hold" in wp:
            if self.wp_steps >= wp["hold"]:
                if "grasped" in wp:  # remember where the object stood, to see whether the lift took it along
                    self.grasp_bottom = footprint(env, wp["grasped"]).bottom
                    self.grasp_height = env.eef_pos()[2]
                    self.grasp_offset = None
                self._next()
            return action.astype(np.float32)
        eef = env.eef_pos()
        target = np.array(wp["pos"], dtype=np.float64)
        if "track" in wp:  # steer the held object's center (not the hand) onto the goal's xy
            fp = footprint(env, wp["track"])
            if not self._holding(env, fp) and self.retries.get(wp["track"], 0) < self.cfg.max_retries:
                self.retries[wp["track"]] = self.retries.get(wp["track"], 0) + 1  # dropped or missed: open, retry
                self.stage = max(0, self.stage - 2)
                self.waypoints = [{"hold": self.cfg.open_steps, "grip": -1.0},
                                  {"pos": eef + [0, 0, self.hover * 0.5], "rot": wp["rot"], "grip": -1.0,
                                   "tol": 0.02}]
                self.wp_steps, self.best, self.best_step = 0, np.inf, 0
                return self.act(env)
            target[:2] += eef[:2] - fp.center[:2]
        err = target - eef
        speed = min(self.speed, wp.get("speed", self.speed))
        action[:3] = np.clip(self.cfg.gain * err / POS_SCALE, -speed, speed)
        rot_err = _axis_angle(wp["rot"] @ env.eef_mat().T)
        action[3:6] = np.clip(rot_err / ROT_SCALE, -1.0, 1.0)
        # the clean command is the label, the noisy one is executed (and clipped: OSC clips at 1 anyway, so a
        # label above 1 from a jittered speed > 1 means the same motion)
        self.label = action.astype(np.float32)
        noise = self.rng.normal(0.0, self.cfg.action_noise, 6)
        action[:6] = np.clip(action[:6] + noise, -1.0, 1.0)
        dist = float(np.linalg.norm(err))
        if dist < self.best - self.cfg.stall_progress:
            self.best, self.best_step = dist, self.wp_steps
        stalled = self.wp_steps - self.best_step >= self.cfg.stall_steps
        if (dist < wp.get("tol", self.cfg.tol) or stalled) and np.linalg.norm(rot_err) < 0.15:
            self._next()
        elif self.wp_steps >= self.cfg.waypoint_timeout:
            self._next()
        return action.astype(np.float32)

    def _holding(self, env: LiberoEnv, fp: Footprint) -> bool:
        """The lift took the object along, and since then it stays where it hung in the hand."""
        offset = env.eef_pos() - fp.center
        if self.grasp_offset is None:  # first check, right after the lift
            rise, hand_rise = fp.bottom - self.grasp_bottom, env.eef_pos()[2] - self.grasp_height
            if rise < self.cfg.min_lift * hand_rise:  # (a bowl held by its rim tilts, and rises less)
                return False
            self.grasp_offset = offset
        return bool(np.linalg.norm(offset - self.grasp_offset) < self.cfg.slip_tolerance)

    def _next(self) -> None:
        self.waypoints.pop(0)
        self.wp_steps = 0
        self.best, self.best_step = np.inf, 0


def measure(suite: str, tasks: list[str] | None = None, episodes: int = 10, seed: int = 0,
            progress: bool = True) -> list[dict]:
    """Per-task expert success by LIBERO's own predicate, without rendering: [{task, index, successes, ...}]."""
    import time

    from tqdm import tqdm

    from .collect import episode_rng
    from .libero import list_tasks
    from .rollout import ExpertAgent, run_episode
    from .sims import SIMS, select_tasks

    ids = select_tasks(SIMS["libero"], suite, tasks)
    by_id = {str(t.index): t for t in list_tasks(suite)}
    rows = []
    bar = tqdm(total=len(ids) * episodes, desc=f"expert {suite}", unit="ep", disable=not progress)
    for tid in ids:
        env = LiberoEnv(suite, by_id[tid], render=False)
        expert = LiberoPickPlaceExpert()
        if not expert.supports(env):  # not a pick-and-place goal (drawers, knobs, ...)
            rows.append({"suite": suite, "index": int(tid), "task": env.prompt, "episodes": 0, "successes": 0,
                         "success_rate": None, "mean_length": None, "failed_episodes": [],
                         "steps_per_second": None, "goal": env.goal()})
            env.close()
            bar.update(episodes)
            continue
        wins, lengths, steps, t0 = [], [], 0, time.perf_counter()
        for k in range(episodes):
            rec = run_episode(env, k, ExpertAgent(expert, episode_rng(seed, tid, k)), render_every=0)
            wins.append(rec.success)
            steps += rec.steps
            if rec.success:
                lengths.append(rec.steps)
            bar.update(1)
        rows.append({"suite": suite, "index": int(tid), "task": env.prompt, "episodes": episodes,
                     "successes": int(sum(wins)), "success_rate": float(np.mean(wins)),
                     "mean_length": float(np.mean(lengths)) if lengths else None,
                     "failed_episodes": [k for k, w in enumerate(wins) if not w],
                     "steps_per_second": steps / (time.perf_counter() - t0)})
        env.close()
    bar.close()
    return rows


def main(argv: list[str] | None = None) -> int:
    """python -m contextflow.sim_clients.libero_expert --suite libero_object [--tasks ...] [--episodes 10]"""
    import argparse
    import json

    p = argparse.ArgumentParser(description="Measure the scripted expert's per-task success (no rendering).")
    p.add_argument("--suite", nargs="+", default=["libero_object", "libero_spatial"])
    p.add_argument("--tasks", nargs="*")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", help="also write the rows here")
    args = p.parse_args(argv)
    rows = [r for s in args.suite for r in measure(s, args.tasks, args.episodes, args.seed)]
    print("| suite | # | task | success | mean steps |\n|---|---|---|---|---|")
    for r in rows:
        length = f"{r['mean_length']:.0f}" if r["mean_length"] else "-"
        score = f"{r['successes']}/{r['episodes']}" if r["episodes"] else "no expert (goal: " + str(r["goal"]) + ")"
        print(f"| {r['suite']} | {r['index']} | {r['task']} | {score} | {length} |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=2)
    return 0


if __name__ == "__main__":
    import sys

    sys.exit(main())
