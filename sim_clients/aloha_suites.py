"""The paper's three ALOHA suites as seeded task families on gym-aloha's bimanual scene (aloha_scenes.py).

    pick_place/<object>/<hand>  "pick up the <object> and place it in the basket with the <hand> hand": the basket
                                in front of the left arm means the left hand, in front of the middle the right;
                                8 object kinds, 1-3 distractors, object and basket positions seeded.
    uncap/<pen>/<hand>          "pick up the <pen> with the <hand> hand, grasp the cap with the other hand and
                                uncap it": the cap on a slide joint that gives way only to a pull along the pen.
    put_in_box/<object>/right   "pick up the <object> with the right hand, place it in the box and close the box":
                                the left hand closes the hinged lid.

A configuration (`SuiteConfig`, named like `pick_place/banana/left`) is a task `AlohaEnv` makes (sim_clients/
aloha.py): the same 14-d joint state and action, 50 Hz, gym-aloha's cameras. Episode i's layout is fixed by the
env's seed and i (`sample_layout`); success reads the sim (`success`): the object in the basket and let go; the cap
3 cm off; the object in the box and the lid shut. The held-out and seen configurations are in aloha_splits.json.

    python -m contextflow.sim_clients.aloha_suites --check-experts --layouts 100
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from contextflow.sim_clients import aloha_scenes as scenes

SUITES = ("pick_place", "uncap", "put_in_box")
HANDS = ("left", "right")
SPLITS_PATH = Path(__file__).with_name("aloha_splits.json")
CAP_OPEN_M = 0.03  # the cap counts as off once it slid this far along the pen
LID_SHUT_RAD = 0.15  # the lid counts as shut within this angle of closed


def slug(name: str) -> str:
    return name.replace(" ", "_")


@dataclass(frozen=True)
class SuiteConfig:
    """One configuration of a suite: which object (or pen) and which hand. `hand` is the hand that picks the object
    up (uncap: the pen; the other hand takes the cap)."""

    suite: str
    item: str  # a kind of aloha_scenes: PICK_OBJECTS, PENS or BOX_OBJECTS
    hand: str

    @property
    def name(self) -> str:
        return f"{self.suite}/{slug(self.item)}/{self.hand}"

    @property
    def prompt(self) -> str:
        if self.suite == "pick_place":
            return f"pick up the {self.item} and place it in the basket with the {self.hand} hand"
        if self.suite == "uncap":
            return f"pick up the {self.item} with the {self.hand} hand, grasp the cap with the other hand and uncap it"
        return f"pick up the {self.item} with the {self.hand} hand, place it in the box and close the box"

    @property
    def plan(self) -> str:
        """The expert's planner in aloha_suite_experts.py."""
        return f"plan_{self.suite}"

    @property
    def objects(self) -> tuple[str, ...]:
        """Free joints of every movable object in the scene (what `AlohaEnv.object_poses` reports)."""
        return tuple(scenes.joint_name(k) for k in suite_items(self.suite))


def suite_items(suite: str) -> tuple[str, ...]:
    kinds = {"pick_place": scenes.PICK_OBJECTS, "uncap": scenes.PENS, "put_in_box": scenes.BOX_OBJECTS}[suite]
    return tuple(kinds)


CONFIGS: dict[str, SuiteConfig] = {c.name: c for c in (
    *(SuiteConfig("pick_place", k, h) for k in scenes.PICK_OBJECTS for h in HANDS),
    *(SuiteConfig("uncap", k, h) for k in scenes.PENS for h in HANDS),
    *(SuiteConfig("put_in_box", k, "right") for k in scenes.BOX_OBJECTS),
)}


def get_config(name: str) -> SuiteConfig | None:
    """The configuration named `name` (e.g. pick_place/banana/left), None if there is none."""
    return CONFIGS.get(name)


def list_configs(suite: str | None = None) -> list[str]:
    return [n for n, c in CONFIGS.items() if suite is None or c.suite == suite]


def load_splits(path: str | Path = SPLITS_PATH) -> dict[str, dict[str, list[str]]]:
    """{suite: {"seen": [config names], "unseen": [config names]}} from the committed split file."""
    data = json.loads(Path(path).read_text())
    return {s: {"seen": list(v["seen"]), "unseen": list(v["unseen"])} for s, v in data["suites"].items()}


# ---- layouts ----------------------------------------------------------------------------------------------------
@dataclass
class Layout:
    """One episode's arrangement: free-body poses (xyz + wxyz) of every object (unused ones on the shelf), fixture
    body positions, hinge and slide angles, and which object is the target."""

    objects: dict[str, np.ndarray]
    fixtures: dict[str, np.ndarray] = field(default_factory=dict)
    joints: dict[str, float] = field(default_factory=dict)
    target: str = ""  # free joint of the object the task is about
    distractors: tuple[str, ...] = ()


def yaw_quat(yaw: float) -> np.ndarray:
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


# Where things go (world frame, m). Both hands reach the object region; the basket's place names the hand.
PICK_TARGET_REGION = ((-0.04, 0.10), (0.54, 0.66))
PICK_DISTRACTOR_REGION = ((-0.12, 0.20), (0.50, 0.74))
BASKET_REGION = {"left": ((-0.24, -0.18), (0.44, 0.56)),  # in front of the left arm
                 "right": ((-0.03, 0.05), (0.36, 0.41))}  # in front of the middle
# The pen's region (issue 44): the demo's joints replayed open loop uncap a pen only within ~4 cm of where the
# demo's lay (a 4 cm grid, x -0.16..0.16 by y 0.34..0.74, green_highlighter/left and black_pen/right, demo pen at
# (0.00, 0.505)), so the old 6 x 10 cm region ((-0.03, 0.03), (0.48, 0.58)) let that replay pass 13/20 held-out
# trials. On every point of that grid the scripted expert and the demo moved by the pen's true displacement
# (bench/aloha_retarget.py's oracle) both succeeded; 20 x 24 cm keeps a margin inside it. Measured with it: experts
# 100/100 on each of the 8 uncap configurations; held-out uncap (layouts 200-209, seed 11, demo on layout 100000)
# replay 5/20 (was 13/20), oracle 20/20 (was 20/20). The yaw stays +-0.1 rad: retargeting moves a demo by a
# translation only, so a pen turned further would put the moved cap hand off the cap (reasoned, not measured).
PEN_REGION = ((-0.10, 0.10), (0.42, 0.66))
BOX_REGION = ((-0.10, -0.05), (0.46, 0.56))
EGG_REGION = ((0.08, 0.16), (0.44, 0.60))
YAW_NOISE = 0.2  # rad, objects' yaw about their resting pose


def _uniform(rng: np.random.Generator, region) -> np.ndarray:
    (x0, x1), (y0, y1) = region
    return np.array([rng.uniform(x0, x1), rng.uniform(y0, y1)])


def _parked(suite: str) -> dict[str, np.ndarray]:
    kinds = {"pick_place": scenes.PICK_OBJECTS, "uncap": scenes.PENS, "put_in_box": scenes.BOX_OBJECTS}[suite]
    out = {}
    for i, (name, kind) in enumerate(kinds.items()):
        h = kind.radius if isinstance(kind, scenes.PenKind) else kind.half_height
        out[scenes.joint_name(name)] = np.concatenate([scenes.parked_position(i, h), [1.0, 0, 0, 0]])
    return out


def _on_table(xy: np.ndarray, half_height: float, yaw: float) -> np.ndarray:
    return np.concatenate([xy, [half_height + 0.002], yaw_quat(yaw)])


def sample_layout(config: SuiteConfig, seed: int) -> Layout:
    """Episode layout from a seed (the same seed, the same layout)."""
    rng = np.random.default_rng(int(seed))
    objects = _parked(config.suite)
    target = scenes.joint_name(config.item)
    if config.suite == "pick_place":
        basket = _uniform(rng, BASKET_REGION[config.hand])
        kind = scenes.PICK_OBJECTS[config.item]
        xy = _uniform(rng, PICK_TARGET_REGION)
        objects[target] = _on_table(xy, kind.half_height, rng.uniform(-YAW_NOISE, YAW_NOISE))
        others = [k for k in scenes.PICK_OBJECTS if k != config.item]
        chosen = [others[i] for i in rng.choice(len(others), size=int(rng.integers(1, 4)), replace=False)]
        placed = [xy]
        for name in chosen:
            for _ in range(200):  # rejection: clear of the target's grasp, the others and the basket
                p = _uniform(rng, PICK_DISTRACTOR_REGION)
                clear_basket = np.all(np.abs(p - basket) > scenes.BASKET_HALF + 0.04)
                if (np.linalg.norm(p - xy) > 0.11 and all(np.linalg.norm(p - q) > 0.075 for q in placed[1:])
                        and clear_basket):
                    break
            placed.append(p)
            other = scenes.PICK_OBJECTS[name]
            objects[scenes.joint_name(name)] = _on_table(p, other.half_height, rng.uniform(-np.pi, np.pi))
        return Layout(objects, fixtures={"basket": np.array([*basket, 0.0])}, target=target,
                      distractors=tuple(scenes.joint_name(n) for n in chosen))
    if config.suite == "uncap":
        pen = scenes.PENS[config.item]
        xy = _uniform(rng, PEN_REGION)
        yaw = (0.0 if config.hand == "left" else np.pi) + rng.uniform(-0.1, 0.1)  # the cap toward the other hand
        objects[target] = _on_table(xy, pen.radius + 0.002, yaw)
        return Layout(objects, joints={scenes.body_name(config.item) + "_cap_joint": 0.0}, target=target)
    box = _uniform(rng, BOX_REGION)
    kind = scenes.BOX_OBJECTS[config.item]
    objects[target] = _on_table(_uniform(rng, EGG_REGION), kind.half_height, rng.uniform(-np.pi, np.pi))
    return Layout(objects, fixtures={"box": np.array([*box, 0.0])}, joints={"box_lid_hinge": scenes.LID_OPEN},
                  target=target)


def apply_layout(physics, layout: Layout) -> None:
    """Put the layout's objects, fixtures and joints in the scene (inside the caller's physics.reset_context()).
    Objects the layout does not use float under the table, weightless (gravity compensated), touching nothing, so
    they cost the solver no contacts."""
    named = physics.named
    for name, pos in layout.fixtures.items():
        named.model.body_pos[name] = pos
    used = {layout.target, *layout.distractors}
    for name, pose in layout.objects.items():
        named.data.qpos[name] = pose
        named.model.body_gravcomp[name.removesuffix("_joint")] = 0.0 if name in used else 1.0
    for name, value in layout.joints.items():
        named.data.qpos[name] = value


# ---- what the sim says ------------------------------------------------------------------------------------------
_GEOM_NAMES: dict[int, list[str]] = {}  # id(model) -> geom names by id (looked up once per scene)


def _contacts(physics) -> set[tuple[str, str]]:
    model, data = physics.model, physics.data
    names = _GEOM_NAMES.get(id(model.ptr))
    if names is None:
        names = _GEOM_NAMES[id(model.ptr)] = [model.id2name(i, "geom") or "" for i in range(model.ngeom)]
    pairs = set()
    n = data.ncon
    for g1, g2 in zip(data.contact.geom1[:n].tolist(), data.contact.geom2[:n].tolist()):
        pairs.add((names[g1], names[g2]))
        pairs.add((names[g2], names[g1]))
    return pairs


def _touches(pairs, geom: str, prefix: str) -> bool:
    return any(a == geom and b.startswith(prefix) for a, b in pairs)


FINGERS = "vx300s_"  # every gripper-finger geom's prefix (both arms); arm links have no contact pairs with objects


def _held(pairs, geom: str) -> bool:
    return any(a == geom and b.startswith(FINGERS) and "finger" in b for a, b in pairs)


def _in_tray(pos: np.ndarray, center: np.ndarray, half: float, top: float) -> bool:
    inner = half - 0.008
    return bool(np.all(np.abs(pos[:2] - center[:2]) < inner) and center[2] < pos[2] < center[2] + top)


def stage(physics, config: SuiteConfig, layout: Layout) -> int:
    """Progress 0-4 as gym-aloha's rewards count it; 4 is the suite's success predicate."""
    pairs = _contacts(physics)
    named = physics.named
    geom = layout.target.removesuffix("_joint")
    pos = np.array(named.data.xpos[geom])
    if config.suite == "pick_place":
        held, on_table = _held(pairs, geom), _touches(pairs, geom, "table")
        basket = np.array(named.data.xpos["basket"])
        inside = _in_tray(pos, basket, scenes.BASKET_HALF, 2 * scenes.BASKET_WALL[1] + 0.02)
        if inside and not held:
            return 4
        return 3 if inside else 2 if held and not on_table else 1 if held else 0
    if config.suite == "uncap":
        opened = float(named.data.qpos[geom + "_cap_joint"][0])
        if opened >= CAP_OPEN_M:
            return 4
        cap_held = _held(pairs, geom + "_cap")
        lifted = _held(pairs, geom) and not _touches(pairs, geom, "table")
        return 3 if cap_held and lifted else 2 if lifted else 1 if _held(pairs, geom) else 0
    box = np.array(named.data.xpos["box"])
    inside = _in_tray(pos, box, scenes.BOX_HALF[0], 2 * scenes.BOX_WALL[1])
    shut = abs(float(named.data.qpos["box_lid_hinge"][0])) < LID_SHUT_RAD
    if inside and shut and not _held(pairs, geom):
        return 4
    return 3 if inside and shut else 2 if inside else 1 if _held(pairs, geom) else 0


def labels(physics, config: SuiteConfig, layout: Layout) -> dict[str, np.ndarray]:
    """Privileged world positions (m, float32 [3]): the target object and its destination (the basket's floor
    centre; the cap; the box's floor centre)."""
    named = physics.named
    target = layout.target.removesuffix("_joint")
    dest = {"pick_place": "basket", "uncap": target + "_cap", "put_in_box": "box"}[config.suite]
    return {"target_pos": np.array(named.data.xpos[target], dtype=np.float32),
            "destination_pos": np.array(named.data.xpos[dest], dtype=np.float32)}


def make_sim_task(config: SuiteConfig):
    """A dm_control task on gym-aloha's BimanualViperXTask (its action units and state) that resets to the layout
    in `task.layout` and rewards `stage`."""
    from gym_aloha.constants import START_ARM_POSE
    from gym_aloha.tasks.sim import BimanualViperXTask

    class SuiteTask(BimanualViperXTask):
        max_reward = 4

        def __init__(self):
            super().__init__()
            self.layout: Layout | None = None

        def initialize_episode(self, physics):
            if self.layout is None:
                raise RuntimeError("SuiteTask: set .layout before the episode starts")
            with physics.reset_context():
                physics.named.data.qpos[:16] = START_ARM_POSE
                np.copyto(physics.data.ctrl, START_ARM_POSE)
                apply_layout(physics, self.layout)

        def get_reward(self, physics):
            return stage(physics, config, self.layout)

    return SuiteTask()


# ---- the experts' check -----------------------------------------------------------------------------------------
def check_experts(names: list[str], layouts: int, seed: int = 0, progress: bool = True,
                  json_path: str | Path | None = None) -> list[dict]:
    """Run each configuration's scripted expert on `layouts` seeded layouts (state only, no rendering). An episode
    whose physics diverges (MuJoCo's bad-acceleration warning) counts as a failure and is counted apart. Rows are
    written to `json_path` after each configuration."""
    from dm_control.rl.control import PhysicsError
    from tqdm import tqdm

    from contextflow.sim_clients.aloha import make_aloha_env
    from contextflow.sim_clients.aloha_expert import make_aloha_expert

    rows = []
    bar = tqdm(total=len(names) * layouts, desc="experts", unit="ep", disable=not progress, dynamic_ncols=True)
    for name in names:
        env, expert = make_aloha_env(name, seed=seed), make_aloha_expert(name)
        wins, steps, diverged = 0, [], 0
        for episode in range(layouts):
            try:
                env.reset(episode)
                expert.reset(env, np.random.default_rng([seed, episode]))
                while not env.done():
                    env.step(expert.act(env))
            except PhysicsError:
                diverged += 1
            else:
                wins += env.success()
                if env.success():
                    steps.append(env.steps)
            bar.update(1)
            bar.set_postfix_str(f"{name} {wins}/{episode + 1}")
        rows.append({"config": name, "success": wins, "layouts": layouts, "physics_errors": diverged,
                     "mean_steps": float(np.mean(steps)) if steps else None, "seed": seed})
        bar.write(table(rows[-1:]).splitlines()[2])
        if json_path:
            Path(json_path).write_text(json.dumps(rows, indent=1))
        env.close()
    bar.close()
    return rows


def table(rows: list[dict]) -> str:
    lines = ["| configuration | success | rate | mean steps | physics errors |", "|---|---|---|---|---|"]
    for r in rows:
        steps = f"{r['mean_steps']:.0f}" if r["mean_steps"] is not None else "-"
        lines.append(f"| {r['config']} | {r['success']}/{r['layouts']} | {100 * r['success'] / r['layouts']:.0f}% "
                     f"| {steps} | {r.get('physics_errors', 0)} |")
    total, n = sum(r["success"] for r in rows), sum(r["layouts"] for r in rows)
    lines.append(f"\nall: {total}/{n} ({100 * total / max(n, 1):.1f}%)")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="The ALOHA suites' configurations and their scripted experts.")
    p.add_argument("--check-experts", action="store_true", help="measure each expert's success rate")
    p.add_argument("--layouts", type=int, default=100, help="seeded layouts per configuration (episodes 0..N-1)")
    p.add_argument("--configs", nargs="*", help="configuration names or suite names (default: all)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", help="also write the rows here (after each configuration)")
    args = p.parse_args(argv)
    names = []
    for item in args.configs or list(SUITES):
        names += list_configs(item) if item in SUITES else [item]
    unknown = [n for n in names if n not in CONFIGS]
    if unknown:
        p.error(f"--configs: unknown {unknown}; expected suite names ({', '.join(SUITES)}) or configurations")
    if not args.check_experts:
        print("\n".join(f"{n}\t{CONFIGS[n].prompt}" for n in names))
        return 0
    rows = check_experts(names, args.layouts, seed=args.seed, json_path=args.json)
    print(table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
