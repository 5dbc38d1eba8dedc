"""The ALOHA suites' scenes: gym-aloha's bimanual ViperX scene (table, arms, cameras, actuators, physics) with the
suites' objects added as MuJoCo primitive geoms, in a joint-controlled and a mocap (end-effector) variant.

Both variants are gym-aloha's own transfer-cube XML files with the cube and the keyframe taken out and a suite's
bodies put in, compiled from memory against gym-aloha's asset folder (includes and meshes), so the arms, cameras
and actuators are gym-aloha's byte for byte. Every object that a suite's configurations may use is in the scene;
those a layout leaves out float weightless under the table, where no camera sees them (the model stays one per
suite).
"""

from __future__ import annotations

import functools
import xml.etree.ElementTree as ET
from dataclasses import dataclass

import numpy as np

# gym-aloha's tabletop mesh spans x -0.61..0.61, y 0.22..0.98 (world frame, m); its top is z = 0; the arms' bases
# stand at x = -+0.469, y = 0.5.
PARK_Z = -0.25  # where unused objects float, under the table (no camera sees there)


@dataclass(frozen=True)
class ObjectKind:
    """A graspable object made of one MuJoCo primitive. Elongated kinds lie along world x (the direction both arms
    reach in), so the fingers, which close along world y, close across them."""

    name: str  # in the prompt, e.g. "banana"
    geom: str  # MuJoCo geom type: box, cylinder, capsule, sphere, ellipsoid
    size: tuple[float, ...]  # MuJoCo's geom size (half-extents / radius, half-length)
    rgba: tuple[float, float, float, float]
    mass: float = 0.05
    lying: bool = False  # a cylinder or capsule turned to lie along x

    @property
    def half_height(self) -> float:
        """Height of the geom's centre above the table when it rests upright (m)."""
        if self.geom == "box" or self.geom == "ellipsoid":
            return self.size[2]
        if self.geom == "sphere" or self.lying:
            return self.size[0]
        return self.size[1]  # an upright cylinder or capsule (capsules add their radius)


# Pick-and-place objects: shapes, sizes and colours that differ (the paper's Supp. table has 10-cm-scale objects).
PICK_OBJECTS: dict[str, ObjectKind] = {k.name: k for k in (
    ObjectKind("red cube", "box", (0.02, 0.02, 0.02), (0.9, 0.1, 0.1, 1)),
    ObjectKind("blue block", "box", (0.035, 0.016, 0.018), (0.15, 0.3, 0.9, 1)),
    ObjectKind("banana", "capsule", (0.016, 0.035), (0.95, 0.85, 0.2, 1), lying=True),
    ObjectKind("green can", "cylinder", (0.02, 0.03), (0.2, 0.7, 0.25, 1)),
    ObjectKind("orange ball", "sphere", (0.021,), (1.0, 0.5, 0.1, 1)),
    ObjectKind("purple bottle", "cylinder", (0.016, 0.045), (0.55, 0.25, 0.75, 1)),
    ObjectKind("white egg", "ellipsoid", (0.02, 0.02, 0.026), (0.95, 0.95, 0.9, 1)),
    ObjectKind("pink eraser", "box", (0.03, 0.013, 0.012), (1.0, 0.55, 0.7, 1)),
)}

# Put-in-box objects: the paper's white egg (seen) and a red egg (unseen), a little smaller.
BOX_OBJECTS: dict[str, ObjectKind] = {k.name: k for k in (
    ObjectKind("white egg", "ellipsoid", (0.02, 0.02, 0.026), (0.95, 0.95, 0.9, 1)),
    ObjectKind("red egg", "ellipsoid", (0.018, 0.018, 0.024), (0.85, 0.15, 0.1, 1)),
)}


@dataclass(frozen=True)
class PenKind:
    """A pen lying along x: a body cylinder and a cap on a slide joint along the pen's axis that gives way only to a
    pull along the axis greater than `cap_force` (the joint's frictionloss)."""

    name: str
    radius: float  # the body's (m); the cap is 2 mm wider
    body_half: float  # the body's half-length (m)
    cap_half: float  # the cap's half-length (m)
    rgba: tuple[float, float, float, float]
    cap_force: float  # N

    @property
    def cap_offset(self) -> float:
        """The cap's centre on the pen's axis from the body's centre when closed (it covers 1 cm of the body)."""
        return self.body_half + self.cap_half - 0.01


PENS: dict[str, PenKind] = {k.name: k for k in (
    PenKind("blue pen", 0.009, 0.06, 0.025, (0.15, 0.3, 0.9, 1), cap_force=1.0),
    PenKind("red marker", 0.012, 0.055, 0.03, (0.85, 0.15, 0.1, 1), cap_force=2.0),
    PenKind("green highlighter", 0.013, 0.05, 0.028, (0.2, 0.75, 0.3, 1), cap_force=1.5),
    PenKind("black pen", 0.008, 0.07, 0.022, (0.1, 0.1, 0.1, 1), cap_force=0.8),
)}
CAP_TRAVEL = 0.12  # m the cap slides before it leaves the pen (the joint's range)

BASKET_HALF = 0.07  # m, outer half-size in x and y
BASKET_WALL = (0.005, 0.025)  # m, half-thickness and half-height of the walls
BOX_HALF = (0.06, 0.06)  # m, the box's outer half-size in x and y
BOX_WALL = (0.005, 0.035)
LID_OPEN = -1.75  # rad, the lid's hinge at rest open (about 100 degrees, leaning toward the left arm)


def body_name(kind_name: str) -> str:
    return "obj_" + kind_name.replace(" ", "_")


def joint_name(kind_name: str) -> str:
    return body_name(kind_name) + "_joint"


def _fmt(values) -> str:
    return " ".join(f"{v:.6g}" for v in values)


def _inertial(parent: ET.Element, mass: float, half_extents, pos=(0, 0, 0)) -> None:
    """An explicit inertial (gym-aloha's compiler takes inertia only from geom groups 4-5): a solid box's."""
    a, b, c = (2 * np.asarray(half_extents, dtype=float)) ** 2
    ET.SubElement(parent, "inertial", pos=_fmt(pos), mass=f"{mass:g}",
                  diaginertia=_fmt((mass * (b + c) / 12, mass * (a + c) / 12, mass * (a + b) / 12)))


def _extents(kind: ObjectKind) -> tuple[float, float, float]:
    """Half-extents along world x, y, z of a kind at rest (unturned)."""
    if kind.geom in ("box", "ellipsoid"):
        return kind.size[:3]
    if kind.geom == "sphere":
        return (kind.size[0],) * 3
    r, h = kind.size[:2]
    length = h + (r if kind.geom == "capsule" else 0)
    return (length, r, r) if kind.lying else (r, r, length)


def _object_body(kind: ObjectKind, parked_at: tuple[float, float, float]) -> ET.Element:
    body = ET.Element("body", name=body_name(kind.name), pos=_fmt(parked_at))
    ET.SubElement(body, "joint", name=joint_name(kind.name), type="free", frictionloss="0.01")
    _inertial(body, kind.mass, _extents(kind))
    geom = ET.SubElement(body, "geom", name=body_name(kind.name), type=kind.geom, size=_fmt(kind.size),
                         rgba=_fmt(kind.rgba), condim="4", friction="1 0.005 0.0001",
                         solimp="2 1 0.01", solref="0.01 1")
    if kind.lying:
        geom.set("euler", "0 1.5708 0")
    if kind.geom in ("sphere", "ellipsoid"):  # round things would roll off: rolling friction holds them
        geom.set("condim", "6")
        geom.set("friction", "1 0.02 0.02")
    return body


def _tray(name: str, half: tuple[float, float], wall: tuple[float, float], rgba) -> ET.Element:
    """A static open box (floor and four walls) whose body origin is the floor's centre on the table."""
    body = ET.Element("body", name=name, pos="0 0 0")
    hx, hy = half
    t, h = wall
    ET.SubElement(body, "geom", name=f"{name}_floor", type="box", size=_fmt((hx, hy, 0.003)), pos="0 0 0.003",
                  rgba=_fmt(rgba))
    for i, (pos, size) in enumerate((((hx - t, 0, h), (t, hy, h)), ((-hx + t, 0, h), (t, hy, h)),
                                     ((0, hy - t, h), (hx, t, h)), ((0, -hy + t, h), (hx, t, h)))):
        ET.SubElement(body, "geom", name=f"{name}_wall{i}", type="box", size=_fmt(size), pos=_fmt(pos),
                      rgba=_fmt(rgba))
    return body


def _pen_body(pen: PenKind, parked_at) -> ET.Element:
    name = body_name(pen.name)
    body = ET.Element("body", name=name, pos=_fmt(parked_at))
    ET.SubElement(body, "joint", name=name + "_joint", type="free", frictionloss="0.01")
    _inertial(body, 0.015, (pen.body_half, pen.radius, pen.radius))
    common = dict(condim="4", friction="1 0.005 0.0001", solimp="2 1 0.01", solref="0.01 1")
    ET.SubElement(body, "geom", name=name, type="cylinder", size=_fmt((pen.radius, pen.body_half)),
                  euler="0 1.5708 0", rgba=_fmt((0.92, 0.92, 0.92, 1)), **common)
    cap = ET.SubElement(body, "body", name=name + "_cap", pos=_fmt((pen.cap_offset, 0, 0)))
    ET.SubElement(cap, "joint", name=name + "_cap_joint", type="slide", axis="1 0 0",
                  range=_fmt((0, CAP_TRAVEL)), limited="true", frictionloss=f"{pen.cap_force:g}", damping="2")
    _inertial(cap, 0.008, (pen.cap_half, pen.radius, pen.radius))
    ET.SubElement(cap, "geom", name=name + "_cap", type="cylinder", size=_fmt((pen.radius + 0.002, pen.cap_half)),
                  euler="0 1.5708 0", rgba=_fmt(pen.rgba), **common)
    return body


def _lidded_box() -> ET.Element:
    body = _tray("box", BOX_HALF, BOX_WALL, (0.85, 0.75, 0.55, 1))
    hx, hy = BOX_HALF
    top = 2 * BOX_WALL[1]
    lid = ET.SubElement(body, "body", name="box_lid", pos=_fmt((-hx, 0, top)))  # hinge on the left arm's side
    ET.SubElement(lid, "joint", name="box_lid_hinge", type="hinge", axis="0 1 0", range=_fmt((LID_OPEN - 0.05, 0)),
                  limited="true", damping="0.02", armature="0.001")
    _inertial(lid, 0.03, (hx, hy, 0.004), pos=(hx, 0, 0.004))
    ET.SubElement(lid, "geom", name="box_lid", type="box", size=_fmt((hx, hy, 0.004)), pos=_fmt((hx, 0, 0.004)),
                  rgba=(_fmt((0.75, 0.6, 0.4, 1))))
    return body


def suite_bodies(suite: str) -> list[ET.Element]:
    """The bodies a suite adds to gym-aloha's scene: objects parked under the table, fixtures at the origin (a
    layout moves them)."""
    bodies = []
    if suite == "pick_place":
        bodies.append(_tray("basket", (BASKET_HALF, BASKET_HALF), BASKET_WALL, (0.55, 0.35, 0.2, 1)))
        kinds = list(PICK_OBJECTS.values())
        bodies += [_object_body(k, parked_position(i, k.half_height)) for i, k in enumerate(kinds)]
    elif suite == "uncap":
        bodies += [_pen_body(p, parked_position(i, p.radius)) for i, p in enumerate(PENS.values())]
    elif suite == "put_in_box":
        bodies.append(_lidded_box())
        bodies += [_object_body(k, parked_position(i, k.half_height)) for i, k in enumerate(BOX_OBJECTS.values())]
    else:
        raise ValueError(f"suite: expected pick_place, uncap or put_in_box, got {suite!r}")
    return bodies


def parked_position(index: int, half_height: float) -> tuple[float, float, float]:
    """Where object `index` floats, weightless and apart from the others, while a layout does not use it."""
    return (-0.4 + 0.12 * index, 0.6, PARK_Z + half_height)


@functools.lru_cache(maxsize=1)
def gym_aloha_assets() -> dict[str, bytes]:
    """gym-aloha's scene includes and meshes by file name (what the compiler resolves includes against)."""
    from gym_aloha.constants import ASSETS_DIR

    return {p.name: p.read_bytes() for p in ASSETS_DIR.iterdir() if p.suffix in (".xml", ".stl")}


@functools.lru_cache(maxsize=8)
def scene_xml(suite: str, mocap: bool) -> str:
    """gym-aloha's transfer-cube scene (joint-controlled, or its end-effector variant when `mocap`) with the cube
    replaced by the suite's bodies."""
    from gym_aloha.constants import ASSETS_DIR

    source = "bimanual_viperx_end_effector_transfer_cube.xml" if mocap else "bimanual_viperx_transfer_cube.xml"
    root = ET.parse(ASSETS_DIR / source).getroot()
    world = root.find("worldbody")
    for body in world.findall("body"):
        if body.get("name") == "box":
            world.remove(body)
    for key in root.findall("keyframe"):  # its qpos lists the cube
        root.remove(key)
    world.extend(suite_bodies(suite))
    if suite == "put_in_box":  # the lid rests on its hinge's limit, not on the walls (whose contacts made the
        # solver diverge when a finger pressed the lid against them)
        ET.SubElement(root, "contact").append(ET.Element("exclude", body1="box", body2="box_lid"))
    return ET.tostring(root, encoding="unicode")


def make_physics(suite: str, mocap: bool = False):
    """A dm_control Physics of the suite's scene (a fresh model each call: layouts move fixtures in the model)."""
    from dm_control import mujoco as dm_mujoco

    return dm_mujoco.Physics.from_xml_string(scene_xml(suite, mocap), assets=gym_aloha_assets())
