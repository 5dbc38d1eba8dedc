"""What a robot's state and action dims mean, as the model reads them: stored with a checkpoint (config.json
"robot", `ModelConfig.robot`) so the model never names a robot. Two kinds:

`RobotLayout` (kind "hand"): a robot driven by deltas of its hand's pose (LIBERO's Panda under robosuite's OSC). The
action prior (model/prior.py), the retargeting of the demo's path (model/retarget.py) and the demo's grasp and
release points (retarget/localize.py) read it:

- hand_pos: the state dims of the hand's position (x, y, z in metres, robot frame, z up);
- hand_rot: the state dims of its rotation as an axis-angle (radians);
- fingers: the state dims of the fingers' positions (metres; any number, none allowed);
- hand_action: the action dims that move the hand along hand_pos's axes (delta actions);
- action_m: metres one unit of those actions asks for (robosuite's OSC: output_max 0.05);
- step_m: metres one unit of them moves the hand in one control step at the controller's real pace (measured);
- gripper_action, gripper_closes: the action dim of the gripper command, and the sign that closes it (+1: a
  positive command closes, -1: a negative one);
- track_rows: how many rows of a chunk carry the prior back onto the demo's path (the robot's replanning period).

`JointLayout` (kind "joints"): arms commanded by absolute joint targets (ALOHA's two 6-joint ViperX arms and their
grippers). Each `Arm` names its joint dims (the same dims in state and actions) and its gripper's dim; where the
hand is comes from the robot's kinematics (robots/aloha.py), not from the state. The action prior aligns on its
joints and grippers (`align_dims`) and replays the demo's joint targets from there; the retargeting moves the grasping
arm's gripper path and goes back to joints by the robot's inverse kinematics (retarget/joints.py).

Each robot's module (robots/libero.py, robots/aloha.py) declares its layout; `legacy_layout` reads the checkpoints
written before layouts were stored.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class RobotLayout:
    """A hand-delta robot's layout (kind "hand"): see the module docstring."""

    kind = "hand"  # a class attribute, not a field: config.json's "kind" picks the class (`layout_from_dict`)
    name: str
    state_dim: int
    action_dim: int
    hand_pos: tuple[int, ...]
    hand_rot: tuple[int, ...]
    fingers: tuple[int, ...]
    hand_action: tuple[int, ...]
    action_m: float
    step_m: float
    gripper_action: int
    gripper_closes: int = 1
    track_rows: int = 5

    def __post_init__(self) -> None:
        def need(ok: bool, field: str, what: str) -> None:
            if not ok:
                raise ValueError(f"robot layout {self.name!r} {field}: expected {what}, got {getattr(self, field)!r}")

        def is_int(x: Any) -> bool:
            return isinstance(x, int) and not isinstance(x, bool)

        need(isinstance(self.name, str) and bool(self.name), "name", "a non-empty string")
        for name in ("state_dim", "action_dim", "track_rows"):
            need(is_int(getattr(self, name)) and getattr(self, name) >= 1, name, "a positive integer")
        for name, n, dim in (("hand_pos", 3, "state_dim"), ("hand_rot", 3, "state_dim"), ("fingers", None, "state_dim"),
                             ("hand_action", 3, "action_dim")):
            object.__setattr__(self, name, tuple(getattr(self, name)))  # frozen: lists (JSON) become tuples, once
            dims, size = getattr(self, name), getattr(self, dim)
            count = f"{n} distinct" if n else "distinct"
            need((n is None or len(dims) == n) and len(set(dims)) == len(dims)
                 and all(is_int(d) and 0 <= d < size for d in dims), name, f"{count} dims in 0..{size - 1} ({dim})")
        need(len(set(self.align_dims)) == len(self.align_dims), "fingers", "dims apart from hand_pos and hand_rot")
        need(is_int(self.gripper_action) and 0 <= self.gripper_action < self.action_dim
             and self.gripper_action not in self.hand_action, "gripper_action",
             f"a dim in 0..{self.action_dim - 1} (action_dim) apart from hand_action")
        need(self.gripper_closes in (1, -1) and is_int(self.gripper_closes), "gripper_closes", "1 or -1")
        for name in ("action_m", "step_m"):
            value = getattr(self, name)
            need(isinstance(value, (int, float)) and not isinstance(value, bool) and 0 < value <= 1, name,
                 "metres per unit action in (0, 1]")

    @property
    def align_dims(self) -> tuple[int, ...]:
        """The state dims the prior aligns on, in the order a demo's path keeps them: the hand's position (path
        columns 0-2), its rotation (3-5), the fingers (6 on)."""
        return self.hand_pos + self.hand_rot + self.fingers

    def closed(self, grip):  # noqa: ANN001, ANN201 - numpy or torch alike
        """Where the gripper command `grip` (robot units) closes the gripper: a bool array like it."""
        return grip > 0 if self.gripper_closes > 0 else grip < 0

    def check(self, state_dim: int, action_dim: int) -> "RobotLayout":
        """This layout, if it describes vectors of these dims; ValueError naming the field otherwise."""
        return _check_dims(self, state_dim, action_dim)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "RobotLayout":
        """From a config.json "robot" map; an unknown or missing key is refused, naming it."""
        if not isinstance(d, dict):
            raise ValueError(f"robot layout: expected a JSON object, got {type(d).__name__}")
        return _from_dict(cls, {k: v for k, v in d.items() if k != "kind"})


@dataclass(frozen=True)
class Arm:
    """One arm of a joint-space robot: its joint dims (the same in state and actions) and its gripper's dim."""

    name: str
    joints: tuple[int, ...]
    gripper: int


@dataclass(frozen=True)
class JointLayout:
    """A joint-space robot's layout (kind "joints"): see the module docstring.

    gripper_closes: the sign of a command that closes the grippers (-1: ALOHA's 0 closed .. 1 open);
    gripper_threshold: the command at which a gripper counts as closed (ALOHA: below the middle of its range).
    """

    kind = "joints"
    name: str
    state_dim: int
    action_dim: int
    arms: tuple[Arm, ...]
    gripper_closes: int = -1
    gripper_threshold: float = 0.5
    track_rows: int = 5

    def __post_init__(self) -> None:
        arms = tuple(a if isinstance(a, Arm) else Arm(**a) for a in self.arms)
        object.__setattr__(self, "arms", tuple(Arm(a.name, tuple(a.joints), a.gripper) for a in arms))

        def need(ok: bool, field: str, what: str) -> None:
            if not ok:
                raise ValueError(f"robot layout {self.name!r} {field}: expected {what}, got {getattr(self, field)!r}")

        need(isinstance(self.name, str) and bool(self.name), "name", "a non-empty string")
        need(self.state_dim == self.action_dim, "action_dim", f"the state's dims ({self.state_dim}): joint targets")
        dims = [d for a in self.arms for d in (*a.joints, a.gripper)]
        need(len(self.arms) >= 1 and len(set(dims)) == len(dims)
             and all(isinstance(d, int) and 0 <= d < self.state_dim for d in dims), "arms",
             f"arms with distinct joint and gripper dims in 0..{self.state_dim - 1}")
        need(len({a.name for a in self.arms}) == len(self.arms), "arms", "arms with distinct names")
        need(self.gripper_closes in (1, -1), "gripper_closes", "1 or -1")

    @property
    def align_dims(self) -> tuple[int, ...]:
        """The state dims the prior aligns on, in the order a demo's path keeps them: every arm's joints, then every
        arm's gripper (`gripper_columns`)."""
        return tuple(d for a in self.arms for d in a.joints) + tuple(a.gripper for a in self.arms)

    @property
    def gripper_columns(self) -> tuple[int, ...]:
        """Where the grippers are among `align_dims`."""
        n = sum(len(a.joints) for a in self.arms)
        return tuple(range(n, n + len(self.arms)))

    def arm(self, name: str) -> Arm:
        found = [a for a in self.arms if a.name == name]
        if not found:
            raise ValueError(f"robot layout {self.name!r}: no arm {name!r}; expected one of {[a.name for a in self.arms]}")
        return found[0]

    def closed(self, grip):  # noqa: ANN001, ANN201 - numpy or torch alike
        """Where the gripper command `grip` (robot units) closes that gripper: a bool array like it."""
        t = self.gripper_threshold
        return grip > t if self.gripper_closes > 0 else grip < t

    def check(self, state_dim: int, action_dim: int) -> "JointLayout":
        """This layout, if it describes vectors of these dims; ValueError naming the field otherwise."""
        return _check_dims(self, state_dim, action_dim)

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, **dataclasses.asdict(self)}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "JointLayout":
        return _from_dict(cls, {k: v for k, v in d.items() if k != "kind"})


def _check_dims(layout, state_dim: int, action_dim: int):  # noqa: ANN001, ANN202 - either layout
    for name, have in (("state_dim", state_dim), ("action_dim", action_dim)):
        if getattr(layout, name) != have:
            raise ValueError(f"robot layout {layout.name!r} {name}: declares {getattr(layout, name)}, but the "
                             f"model's {name} is {have}")
    return layout


def _from_dict(cls: type, d: dict[str, Any]):  # noqa: ANN202
    """`cls` from a config.json "robot" map; an unknown or missing key is refused, naming it."""
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - set(fields))
    if unknown:
        raise ValueError(f"robot layout: unknown key {unknown[0]!r}; expected keys among {sorted(fields)}")
    missing = [n for n, f in fields.items() if n not in d and f.default is dataclasses.MISSING]
    if missing:
        raise ValueError(f"robot layout: missing key {missing[0]!r}")
    return cls(**d)


Layout = RobotLayout | JointLayout
KINDS: dict[str, type] = {"hand": RobotLayout, "joints": JointLayout}


def layout_from_dict(d: dict[str, Any]) -> Layout:
    """A config.json "robot" map as its layout: "kind" picks the class ("hand" when absent: every layout stored
    before joint-space robots had one was a hand's)."""
    if not isinstance(d, dict):
        raise ValueError(f"robot layout: expected a JSON object, got {type(d).__name__}")
    kind = d.get("kind", "hand")
    if kind not in KINDS:
        raise ValueError(f"robot layout kind: expected one of {sorted(KINDS)}, got {kind!r}")
    return KINDS[kind].from_dict(d)
