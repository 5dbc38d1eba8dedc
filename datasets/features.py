"""Feature mapping: which dataset columns are the model's cameras, its state and its actions.

A dataset names its columns its own way; the model sees cameras by name, one state vector, one action vector.
A `FeatureMap` says, per dataset, which key feeds which. The named ones (`FEATURE_MAPS`):
- `libero`: the public LIBERO LeRobot set (and what `contextflow-collect` writes): `image`, `wrist_image`,
  `state`, `actions`.
- `lerobot`: LeRobot's own names: every `observation.images.<cam>` (camera `<cam>`), `observation.state`, `action`.
- `libero_hdf5`: LIBERO's raw demos: `agentview_rgb` -> `image`, `eye_in_hand_rgb` -> `wrist_image`, state =
  `ee_pos` (3) + `ee_ori` (3) + `gripper_states` (2) = 8 dims, `actions` (7); images turned 180° (LIBERO renders
  upside down; the eval driver turns its images the same way).
- `libero_hdf5_joints`: as `libero_hdf5` with state = `joint_states` (7) + `gripper_states` (2).
- `auto`: `libero` when its names are all present, else `lerobot` (LeRobot layouts); `libero_hdf5` for hdf5.
A JSON file works too: `{"cameras": {"image": "observation.images.top"}, "state": ["observation.state"],
"actions": ["action"], "rotate_180": false}`.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field

from .errors import DatasetError

LEROBOT_IMAGE_PREFIX = "observation.images."
LABEL_PREFIX = "label."  # simulator labels (contextflow-collect --labels): extra columns only trainers ask for
# The classes of the `label.seg.<camera>` masks: each pixel's role in the task's first goal predicate (obj, dest), so
# a class means the same in every scene (the collector writes them, training-only heads read them).
SEG_ROLES = ("background", "robot", "target", "destination", "other_object")


@dataclass(frozen=True)
class FeatureMap:
    # (model camera, dataset key) in the model's camera order; None: every `observation.images.*` of the dataset
    cameras: tuple[tuple[str, str], ...] | None
    state: tuple[str, ...]  # dataset keys concatenated (in this order) into the state vector
    actions: tuple[str, ...]  # dataset keys concatenated into the action vector
    rotate_180: bool = False
    name: str = "custom"
    extra: dict = field(default_factory=dict, compare=False, hash=False)

    @property
    def camera_names(self) -> tuple[str, ...]:
        return tuple(cam for cam, _ in self.cameras or ())

    def keys(self) -> list[str]:
        return [key for _, key in self.cameras or ()] + list(self.state) + list(self.actions)

    def to_dict(self) -> dict:
        return {"name": self.name, "cameras": dict(self.cameras or {}), "state": list(self.state),
                "actions": list(self.actions), "rotate_180": self.rotate_180}


FEATURE_MAPS: dict[str, FeatureMap] = {
    "libero": FeatureMap((("image", "image"), ("wrist_image", "wrist_image")), ("state",), ("actions",),
                         name="libero"),
    "lerobot": FeatureMap(None, ("observation.state",), ("action",), name="lerobot"),
    "libero_hdf5": FeatureMap((("image", "agentview_rgb"), ("wrist_image", "eye_in_hand_rgb")),
                              ("ee_pos", "ee_ori", "gripper_states"), ("actions",), rotate_180=True,
                              name="libero_hdf5"),
    "libero_hdf5_joints": FeatureMap((("image", "agentview_rgb"), ("wrist_image", "eye_in_hand_rgb")),
                                     ("joint_states", "gripper_states"), ("actions",), rotate_180=True,
                                     name="libero_hdf5_joints"),
}


def _as_keys(value, path: str, field_name: str) -> tuple[str, ...]:
    if isinstance(value, str):
        return (value,)
    if isinstance(value, list) and value and all(isinstance(v, str) for v in value):
        return tuple(value)
    raise DatasetError(path, f"feature map field {field_name!r}: expected a key or a list of keys, got {value!r}")


def feature_map_from_dict(d: dict, path: str = "<feature map>") -> FeatureMap:
    if not isinstance(d, dict):
        raise DatasetError(path, f"feature map: expected a JSON object, got {type(d).__name__}")
    unknown = sorted(set(d) - {"cameras", "state", "actions", "rotate_180", "name"})
    if unknown:
        raise DatasetError(path, f"feature map: unknown fields {unknown} (known: cameras, state, actions, rotate_180)")
    for need in ("state", "actions"):
        if need not in d:
            raise DatasetError(path, f"feature map: missing field {need!r}")
    cams = d.get("cameras")
    if cams is not None:
        if not isinstance(cams, dict) or not cams or not all(isinstance(k, str) and isinstance(v, str)
                                                             for k, v in cams.items()):
            raise DatasetError(path, "feature map field 'cameras': expected {model camera: dataset key}")
        cams = tuple(cams.items())
    return FeatureMap(cams, _as_keys(d["state"], path, "state"), _as_keys(d["actions"], path, "actions"),
                      rotate_180=bool(d.get("rotate_180", False)), name=str(d.get("name", "custom")))


def get_feature_map(spec: "str | FeatureMap | dict") -> FeatureMap | str:
    """A name of FEATURE_MAPS, a JSON file, a dict or a FeatureMap -> FeatureMap ("auto" stays "auto")."""
    if isinstance(spec, FeatureMap):
        return spec
    if isinstance(spec, dict):
        return feature_map_from_dict(spec)
    if spec == "auto":
        return "auto"
    if spec in FEATURE_MAPS:
        return FEATURE_MAPS[spec]
    if os.path.isfile(spec):
        try:
            with open(spec) as f:
                d = json.load(f)
        except (OSError, json.JSONDecodeError) as exc:
            raise DatasetError(spec, f"feature map: not readable JSON ({exc})") from exc
        return feature_map_from_dict(d, spec)
    raise DatasetError(spec, f"feature map: neither a named map ({', '.join(['auto', *FEATURE_MAPS])}) nor a JSON file")


def resolve(spec: "str | FeatureMap | dict", available: dict[str, str], source: str,
            default_auto: str | None = None) -> FeatureMap:
    """Check a feature map against a dataset's keys. `available`: {key: kind} with kind "image" | "video" |
    "vector". `auto` picks `libero` when its keys are present, else `default_auto`, else `lerobot`."""
    fmap = get_feature_map(spec)
    if fmap == "auto":
        if all(k in available for k in FEATURE_MAPS["libero"].keys()):
            fmap = FEATURE_MAPS["libero"]
        else:
            fmap = FEATURE_MAPS[default_auto or "lerobot"]
    if fmap.cameras is None:
        cams = tuple((k[len(LEROBOT_IMAGE_PREFIX):], k) for k in sorted(available)
                     if k.startswith(LEROBOT_IMAGE_PREFIX) and available[k] in ("image", "video"))
        if not cams:
            raise DatasetError(source, f"feature map {fmap.name!r}: no `{LEROBOT_IMAGE_PREFIX}*` camera among "
                                       f"the dataset's features {sorted(available)}")
        fmap = FeatureMap(cams, fmap.state, fmap.actions, fmap.rotate_180, fmap.name)
    missing = [k for k in fmap.keys() if k not in available]
    if missing:
        raise DatasetError(source, f"feature map {fmap.name!r} needs {missing}, which the dataset lacks; it has "
                                   f"{sorted(available)} (pass --features with a named map or a JSON mapping)")
    not_images = [key for _, key in fmap.cameras if available[key] not in ("image", "video")]
    not_vectors = [k for k in (*fmap.state, *fmap.actions) if available[k] not in ("vector",)]
    if not_images:
        raise DatasetError(source, f"feature map {fmap.name!r}: {not_images} are not image or video features")
    if not_vectors:
        raise DatasetError(source, f"feature map {fmap.name!r}: {not_vectors} are not numeric vector features")
    return fmap
