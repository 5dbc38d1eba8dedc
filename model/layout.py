"""A robot's layout: which state dims are the hand, its rotation and the fingers, and how an action moves the hand.

The action prior (model/prior.py), the retargeting of the demo's path (model/retarget.py) and the demo's grasp and
release points (model/localize.py) read a robot's state and actions by meaning, not by position. What each dim means
is the robot's (or sim's) declaration, stored with the checkpoint as `ModelConfig.robot` (config.json "robot"), so
the model never names a robot itself:

- hand_pos: the state dims of the hand's position (x, y, z in metres, robot frame, z up);
- hand_rot: the state dims of its rotation as an axis-angle (radians);
- fingers: the state dims of the fingers' positions (metres; any number, none allowed);
- hand_action: the action dims that move the hand along hand_pos's axes (delta actions);
- action_m: metres one unit of those actions asks for (robosuite's OSC: output_max 0.05);
- step_m: metres one unit of them moves the hand in one control step at the controller's real pace (measured);
- gripper_action, gripper_closes: the action dim of the gripper command, and the sign that closes it (+1: a
  positive command closes, -1: a negative one);
- track_rows: how many rows of a chunk carry the prior back onto the demo's path (the robot's replanning period).

A joint-space robot (ALOHA: 14 joint angles and gripper targets) has no hand in its state, so it declares no layout
(`robot` None): its plain models work, an action prior is refused (model/config.py).

`LIBERO` is the layout of LIBERO's Panda (sim_clients/libero.py declares the same). Every checkpoint written before
layouts were stored was trained on LIBERO, so a config.json without "robot" loads as LIBERO when its dims are
LIBERO's (8, 7), else as None (ModelConfig.from_dict).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class RobotLayout:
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
        for name, have in (("state_dim", state_dim), ("action_dim", action_dim)):
            if getattr(self, name) != have:
                raise ValueError(f"robot layout {self.name!r} {name}: declares {getattr(self, name)}, but the "
                                 f"model's {name} is {have}")
        return self

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "RobotLayout":
        """From a config.json "robot" map; an unknown or missing key is refused, naming it."""
        if not isinstance(d, dict):
            raise ValueError(f"robot layout: expected a JSON object, got {type(d).__name__}")
        fields = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - set(fields))
        if unknown:
            raise ValueError(f"robot layout: unknown key {unknown[0]!r}; expected keys among {sorted(fields)}")
        missing = [n for n, f in fields.items() if n not in d and f.default is dataclasses.MISSING]
        if missing:
            raise ValueError(f"robot layout: missing key {missing[0]!r}")
        return cls(**d)


# LIBERO's Panda under robosuite's OSC_POSE controller at 20 Hz (sim_clients/libero.py): state (8) = the hand's xyz,
# the axis-angle of its quaternion, the two fingers; actions (7) = OSC deltas of position and axis-angle, 5 cm per
# unit (robosuite's output_max), then the gripper (-1 open, +1 close). step_m: least squares of the hand's per-step
# displacement on the action over the expert's demos of the four held-out tasks (1.0-1.2 cm). track_rows: the
# evaluation replans every 5 steps.
LIBERO = RobotLayout("libero", state_dim=8, action_dim=7, hand_pos=(0, 1, 2), hand_rot=(3, 4, 5), fingers=(6, 7),
                     hand_action=(0, 1, 2), action_m=0.05, step_m=0.011, gripper_action=6, gripper_closes=1,
                     track_rows=5)


def legacy_layout(state_dim: int, action_dim: int) -> RobotLayout | None:
    """The layout of a checkpoint written before layouts were stored: all were trained on LIBERO, so LIBERO where
    its dims are LIBERO's, else none."""
    return LIBERO if (state_dim, action_dim) == (LIBERO.state_dim, LIBERO.action_dim) else None
