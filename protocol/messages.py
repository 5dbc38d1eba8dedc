"""Message schemas and their validation: metadata, the ops (`OPS`: set_demo, infer, reset), error (names as in
docs/PROTOCOL.md).

Every refusal names the field and what was expected. Accepted observation layouts: ours
({"images": {cam: img}, "state", "prompt"}), openpi's LIBERO layout ("observation/image" -> first camera,
"observation/wrist_image" -> second, "observation/state", "prompt") and its ALOHA layout ("images" of named
cameras, channels first allowed, "state"). Images of another size are resized with padding.
An infer request may carry real-time chunking (`"rtc"`, docs/PROTOCOL.md §5.1.1) when the metadata's "features"
list "rtc".
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from typing import Any, Dict, Union

import numpy as np

from .codec import DEFAULT_MAX_FRAME_BYTES, DEFAULT_MAX_FRAME_ELEMENTS
from .episode import Episode
from .errors import ContextFlowError, ProtocolError, ValidationError, expected
from .images import pad_pixels, resize_with_pad, to_channels_last
from .subsample import DemoSpec, subsample_episode

PROTOCOL = "contextflow/1"
OP_KEY = "op"
REQUEST_ID_KEY = "request_id"  # optional in every request, echoed in its reply (docs/PROTOCOL.md §6.1)
MAX_REQUEST_ID_CHARS = 128
_DEMO_ID = re.compile(r"[0-9a-f]{64}")
OPENPI_LIBERO_IMAGES = ("observation/image", "observation/wrist_image")
OPENPI_LIBERO_STATE = "observation/state"
FEATURE_RTC = "rtc"  # metadata "features" entry: the server takes the "rtc" key of infer requests
FEATURE_RETARGET = "retarget"  # the server moves the demo's path to where its objects are (a demo's `calibration`)


@dataclass(frozen=True)
class Limits:
    """Bounds on what a client may send; published in the metadata so clients can check before sending."""

    max_frame_bytes: int = DEFAULT_MAX_FRAME_BYTES
    max_frame_elements: int = DEFAULT_MAX_FRAME_ELEMENTS  # msgpack arrays and maps per frame, plus their items
    max_demo_steps: int = 10_000
    min_demo_steps: int = 4  # a demo shorter than this shows no motion to imitate
    max_image_side: int = 2048
    max_prompt_chars: int = 1_000

    def to_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


@dataclass(frozen=True)
class Metadata:
    """The first frame of every connection: what the served model expects."""

    preset: str
    cameras: tuple[str, ...]
    image_size: tuple[int, int]
    state_dim: int
    action_dim: int
    action_horizon: int
    flow_steps: int
    demo_spec: DemoSpec = DemoSpec()
    limits: Limits = Limits()
    protocol: str = PROTOCOL
    extra: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {
            "protocol": self.protocol, "preset": self.preset, "cameras": list(self.cameras),
            "image_size": list(self.image_size), "state_dim": self.state_dim, "action_dim": self.action_dim,
            "action_horizon": self.action_horizon, "flow_steps": self.flow_steps,
            "demo_spec": self.demo_spec.to_dict(), "limits": self.limits.to_dict(), **self.extra,
        }

    @property
    def localize_size(self) -> tuple[int, int] | None:
        """[H, W] of the images a retargeting server localizes on where larger than the model's (sampling
        `localize_image_size`, §5.2): the demo's calibrated cameras and an episode's first observation are sent at
        that size. None: the model's own images."""
        sampling = self.extra.get("sampling") or {}
        size = sampling.get("localize_image_size") if sampling.get("retarget", "off") != "off" else None
        if not size:
            return None
        size = (int(size[0]), int(size[1]))
        return None if size == tuple(self.image_size) else size

    @classmethod
    def from_dict(cls, d: Any) -> "Metadata":
        if not isinstance(d, dict):
            raise ProtocolError(f"metadata must be a map, got {type(d).__name__}", "metadata")
        check_protocol(d.get("protocol"))
        known = {"protocol", "preset", "cameras", "image_size", "state_dim", "action_dim", "action_horizon",
                 "flow_steps", "demo_spec", "limits"}
        try:
            limits = {k: int(v) for k, v in d.get("limits", {}).items() if k in Limits.__dataclass_fields__}
            return cls(
                preset=str(d["preset"]), cameras=tuple(d["cameras"]), image_size=tuple(d["image_size"]),
                state_dim=int(d["state_dim"]), action_dim=int(d["action_dim"]),
                action_horizon=int(d["action_horizon"]), flow_steps=int(d["flow_steps"]),
                demo_spec=DemoSpec.from_dict(d["demo_spec"]), limits=Limits(**limits), protocol=d["protocol"],
                extra={k: v for k, v in d.items() if k not in known},
            )
        except KeyError as exc:
            raise ProtocolError(f"metadata lacks {exc.args[0]!r}", f"metadata.{exc.args[0]}") from exc


def _of_robot(meta: "Metadata", what: str) -> str:
    """' (robot 'aloha''s state)' where the metadata names the checkpoint's robot: a client of another robot sees why."""
    robot = meta.extra.get("robot")
    name = robot.get("name") if isinstance(robot, dict) else None
    return f" (the {what} of robot {name!r})" if isinstance(name, str) else ""


def check_protocol(version: Any) -> None:
    """Same major version or a clear error: a contextflow/2 server may change what a message means."""
    ours = PROTOCOL.split("/")[1].split(".")[0]
    if not isinstance(version, str) or not version.startswith("contextflow/"):
        raise ProtocolError(f"expected protocol {PROTOCOL!r}, got {version!r}", "protocol", code="incompatible_protocol")
    theirs = version.split("/", 1)[1].split(".")[0]
    if theirs != ours:
        raise ProtocolError(
            f"protocol {version!r} is incompatible with {PROTOCOL!r} (major version differs)", "protocol",
            code="incompatible_protocol",
        )


@dataclass
class RealTimeChunking:
    """The `rtc` key of an infer request: guide this chunk to continue the previous one (Black et al. 2025)."""

    prev_actions: np.ndarray  # float32 [n, action_dim], robot units: the previous chunk's unexecuted rest, n <= H
    delay: int  # d: control steps that run (from prev_actions) before this chunk arrives; its first d rows freeze
    horizon: int  # s: control steps executed before the next request; rows from H - s on are left free
    beta: float | None = None  # cap on the guidance weight (unset: the server's, 5)
    jacobian: bool | None = None  # False: Jacobian-free guidance (unset: the server's, True)

    def to_wire(self) -> dict[str, Any]:
        out: dict[str, Any] = {"prev_actions": self.prev_actions, "delay": self.delay, "horizon": self.horizon}
        if self.beta is not None:
            out["beta"] = self.beta
        if self.jacobian is not None:
            out["jacobian"] = self.jacobian
        return out

    def to_model(self) -> dict[str, Any]:
        """The per-sample dict model.sample_actions(rtc=[...]) takes (INTERFACES.md)."""
        return {"prev_actions": self.prev_actions, "delay": self.delay, "horizon": self.horizon, "beta": self.beta,
                "jacobian": self.jacobian}


@dataclass
class Observation:
    images: dict[str, np.ndarray]  # {camera: uint8 [H, W, 3]} at the model's image size
    state: np.ndarray  # float32 [state_dim]
    prompt: str | None = None
    seed: int | None = None  # makes the flow noise reproducible (tests, debugging)
    demo_id: str | None = None  # content hash of a demo the server already holds
    rtc: RealTimeChunking | None = None  # absent: plain sampling
    episode_start: bool = False  # a new episode starts here: a retargeting server localizes the demo's objects anew
    carried: "Carried | None" = None  # this episode's estimate from an earlier reply (a reconnect or failover)
    # the images as sent (channels last), kept where the server localizes on larger ones (Metadata.localize_size)
    sent: dict[str, np.ndarray] = field(default_factory=dict, repr=False)

    def view(self, camera: str, size: tuple[int, int]) -> np.ndarray:
        """`camera`'s image at `size` (the localizer's), from the image as sent where it was kept."""
        img = self.sent.get(camera, self.images[camera])
        return img if img.shape[:2] == tuple(size) else resize_with_pad(img, *size)

    def to_model(self, prompt: str) -> dict[str, Any]:
        """The plain dict model.sample_actions takes (INTERFACES.md)."""
        return {"images": self.images, "state": self.state, "prompt": self.prompt or prompt}


RETARGET_STATUSES = ("found", "uncertain", "not_found")
RETARGET_ACTIONS = ("retargeted", "replayed", "refused")
CARRIED_MAX_M = 1.0  # a carried displacement beyond this is no table-top move


@dataclass(frozen=True)
class Carried:
    """An episode's retargeting estimate as a server's reply gave it (§5.1.2), sent back with the observations of
    the same episode: a server that has not localized this episode (a new session after a reconnect, another
    replica after a failover) continues with it instead of localizing mid-episode."""

    object_m: np.ndarray  # float64 [3]
    destination_m: np.ndarray  # float64 [3]
    status: str
    action: str
    object_yaw_rad: float = 0.0  # how far the object turned (a server with sampling.json localize_turn says)

    def to_wire(self) -> dict[str, Any]:
        return {"object_m": [float(x) for x in self.object_m], "destination_m": [float(x) for x in self.destination_m],
                **({"object_yaw_rad": self.object_yaw_rad} if self.object_yaw_rad else {}),
                "status": self.status, "action": self.action}


def parse_carried(d: Any, field: str) -> Carried:
    """An observation's `retarget` map: two displacements [3] (metres, each within CARRIED_MAX_M), a status and an
    action of those a reply gives."""
    if not isinstance(d, dict):
        raise expected(field, "a map: a reply's retarget (object_m, destination_m, status, action)", d)
    moves = {}
    for key in ("object_m", "destination_m"):
        arr = _numeric(_require(d, key, f"{field}.{key}"), f"{field}.{key}", 1, "a vector of 3 numbers (metres)")
        if arr.shape != (3,) or np.abs(arr).max() > CARRIED_MAX_M:
            raise expected(f"{field}.{key}", f"a vector of 3 numbers, metres, each within {CARRIED_MAX_M:g}", arr)
        moves[key] = np.asarray(_require(d, key, f"{field}.{key}"), np.float64)
    for key, choices in (("status", RETARGET_STATUSES), ("action", RETARGET_ACTIONS)):
        value = _require(d, key, f"{field}.{key}")
        if value not in choices:
            raise expected(f"{field}.{key}", f"one of {', '.join(choices)}", value)
    yaw = d.get("object_yaw_rad", 0.0)
    if isinstance(yaw, bool) or not isinstance(yaw, (int, float)) or not abs(yaw) <= np.pi:
        raise expected(f"{field}.object_yaw_rad", "a number of radians within pi (the reply's turn estimate)", yaw)
    return Carried(moves["object_m"], moves["destination_m"], d["status"], d["action"], float(yaw))


# ---------------------------------------------------------------- the ops: one request class each, from_frame validates


@dataclass
class SetDemo:
    """{"op": "set_demo", "demo": episode}: the session's demo from now on."""

    episode: Episode

    @classmethod
    def from_frame(cls, d: dict, meta: Metadata) -> "SetDemo":
        return cls(parse_episode(_require(d, "demo", "demo"), meta))


@dataclass
class Infer:
    """{"op": "infer", "obs": observation}, or the observation itself as a frame without "op" (openpi clients)."""

    observation: Observation

    @classmethod
    def from_frame(cls, d: dict, meta: Metadata) -> "Infer":
        obs = _require(d, "obs", "obs")
        if isinstance(obs, dict) and "demo" in obs:  # would be silently ignored: the demo travels on its own
            raise ValidationError("a demo does not travel inside {'op': 'infer'}: send it with set_demo, or as "
                                  "'demo' of a plain (no-'op') observation frame", "obs.demo")
        return cls(parse_observation(obs, meta, field="obs"))


@dataclass
class Reset:
    """{"op": "reset"}: the session forgets its demo."""

    @classmethod
    def from_frame(cls, d: dict, meta: Metadata) -> "Reset":
        return cls()


Request = Union[SetDemo, Infer, Reset]  # typing.Union: `X | Y` at run time needs Python 3.10


@dataclass(frozen=True)
class Op:
    """A wire op: the frame's "op" value, also the name of its field in the gRPC Request and Reply (grpc_wire.py
    converts by name); its request class, whose `from_frame(map, meta)` validates a frame; and whether parsing is
    heavy (a multi-MB demo: the server parses it off its event loop)."""

    name: str
    request: type
    heavy: bool = False


# Every op, once: parse_request, the server's dispatch and metrics labels and the gRPC mapping read this (to add
# one: docs/INTERFACES.md). Refusals list the ops in this order.
OPS: Dict[str, Op] = {op.name: op for op in (
    Op("set_demo", SetDemo, heavy=True),
    Op("infer", Infer),
    Op("reset", Reset),
)}
PLAIN_OP = "infer"  # a frame without "op" is this op's request, the frame its observation (how openpi clients talk)


def op_named(name: Any) -> Op | None:
    """The op of a frame's "op" value, None for anything else (an unknown name, a number, a list)."""
    return OPS.get(name) if isinstance(name, str) else None


# ---------------------------------------------------------------- field checks


def _numeric(value: Any, field: str, rank: int, what: str) -> np.ndarray:
    if isinstance(value, list):
        try:
            value = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError):
            raise expected(field, what, value) from None
    if not isinstance(value, np.ndarray) or value.dtype.kind not in "biuf":
        raise expected(field, what, value)
    if value.ndim != rank:
        raise expected(field, what, value)
    arr = value.astype(np.float32)
    if not np.isfinite(arr).all():
        raise ValidationError(f"expected finite numbers, got NaN or inf (shape {list(arr.shape)})", field)
    return arr


def _prompt(value: Any, field: str, limits: Limits) -> str | None:
    if value is None:
        return None
    if isinstance(value, np.ndarray) and value.dtype.kind == "U" and value.ndim == 0:
        value = str(value)
    if not isinstance(value, str):
        raise expected(field, "a string", value)
    if len(value) > limits.max_prompt_chars:
        raise ValidationError(f"expected at most {limits.max_prompt_chars} characters, got {len(value)}", field)
    return value


def _image(value: Any, field: str, meta: Metadata) -> np.ndarray:
    return resize_with_pad(_sent_image(value, field, meta), *meta.image_size)


def _sent_image(value: Any, field: str, meta: Metadata) -> np.ndarray:
    img = to_channels_last(value, field)
    if max(img.shape[:2]) > meta.limits.max_image_side or min(img.shape[:2]) < 1:
        raise expected(field, f"image sides between 1 and {meta.limits.max_image_side}", img)
    return img


def _cameras(images: Any, field: str, meta: Metadata) -> dict[str, Any]:
    if not isinstance(images, dict):
        raise expected(field, f"a map of camera name to image, cameras {list(meta.cameras)}", images)
    unknown = [c for c in images if c not in meta.cameras]
    if unknown:
        raise ValidationError(
            f"unknown camera {unknown[0]!r}; this model's cameras are {list(meta.cameras)}", f"{field}.{unknown[0]}",
            code="unknown_camera",
        )
    missing = [c for c in meta.cameras if c not in images]
    if missing:
        raise ValidationError(f"missing camera {missing[0]!r}; expected cameras {list(meta.cameras)}",
                              f"{field}.{missing[0]}", code="missing_field")
    return images


def _int(value: Any, field: str, low: int, high: int, what: str) -> int:
    if not isinstance(value, (int, np.integer)) or isinstance(value, (bool, np.bool_)) or not low <= value <= high:
        raise expected(field, what, value)
    return int(value)


def parse_rtc(d: Any, meta: Metadata, field: str = "rtc") -> RealTimeChunking:
    """Validate the `rtc` map of an infer request against the model's action_dim and horizon H."""
    if FEATURE_RTC not in (meta.extra.get("features") or ()):
        raise ValidationError("this server does not support real-time chunking (its metadata 'features' lacks "
                              "'rtc', e.g. a model without the flow head); send the observation without 'rtc'", field)
    if not isinstance(d, dict):
        raise expected(field, "a map {prev_actions, delay, horizon[, beta, jacobian]}", d)
    h, da = meta.action_horizon, meta.action_dim
    what = f"a matrix [n, {da}] of actions with 1 <= n <= {h} (robot units)"
    prev = _numeric(_require(d, "prev_actions", f"{field}.prev_actions"), f"{field}.prev_actions", 2, what)
    if prev.shape[1] != da or not 1 <= prev.shape[0] <= h:
        raise expected(f"{field}.prev_actions", what, prev)
    horizon = _int(_require(d, "horizon", f"{field}.horizon"), f"{field}.horizon", 0, h,
                   f"an integer execution horizon s with 0 <= s <= {h}")
    delay = _int(_require(d, "delay", f"{field}.delay"), f"{field}.delay", 0, horizon,
                 f"an integer delay d in control steps with 0 <= d <= horizon ({horizon})")
    beta = d.get("beta")
    if beta is not None:
        if (not isinstance(beta, (int, float, np.integer, np.floating)) or isinstance(beta, (bool, np.bool_))
                or not np.isfinite(beta) or beta <= 0):
            raise expected(f"{field}.beta", "a finite number > 0", beta)
        beta = float(beta)
    jacobian = d.get("jacobian")
    if jacobian is not None and not isinstance(jacobian, (bool, np.bool_)):
        raise expected(f"{field}.jacobian", "true or false", jacobian)
    return RealTimeChunking(prev, delay, horizon, beta, None if jacobian is None else bool(jacobian))


def _require(d: dict, key: str, field: str) -> Any:
    if key not in d:
        raise ValidationError(f"required key missing (has {sorted(map(str, d))[:10]})", field, code="missing_field")
    return d[key]


# ---------------------------------------------------------------- messages


def parse_observation(d: Any, meta: Metadata, field: str = "") -> Observation:
    """Validate an observation in any accepted layout; images come out at meta.image_size."""
    prefix = f"{field}." if field else ""
    if not isinstance(d, dict):
        raise expected(field or "observation", "a map", d)
    if OPENPI_LIBERO_STATE in d or OPENPI_LIBERO_IMAGES[0] in d:  # openpi LIBERO layout
        images = {cam: d[key] for cam, key in zip(meta.cameras, OPENPI_LIBERO_IMAGES) if key in d}
        images = {cam: _image(img, prefix + key, meta) for (cam, img), key in zip(images.items(), OPENPI_LIBERO_IMAGES)}
        _cameras(images, prefix + "images", meta)
        sent = {}
        state_key = OPENPI_LIBERO_STATE
    else:
        raw = _cameras(_require(d, "images", prefix + "images"), prefix + "images", meta)
        sent = {cam: _sent_image(raw[cam], f"{prefix}images.{cam}", meta) for cam in meta.cameras}
        images = {cam: resize_with_pad(img, *meta.image_size) for cam, img in sent.items()}
        if meta.localize_size is None:
            sent = {}
        state_key = "state"
    state = _numeric(_require(d, state_key, prefix + state_key), prefix + state_key, 1, f"a vector [{meta.state_dim}]")
    if state.shape != (meta.state_dim,):
        raise expected(prefix + state_key, f"a vector of {meta.state_dim} numbers{_of_robot(meta, 'state')}", state)
    seed = d.get("seed")
    if seed is not None and (not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or not 0 <= seed < 2**63):
        raise expected(prefix + "seed", "a non-negative integer", seed)
    demo_id = d.get("demo_id")
    if demo_id is not None and not (isinstance(demo_id, str) and _DEMO_ID.fullmatch(demo_id)):
        raise expected(prefix + "demo_id", "a demo's id: the 64 lowercase hex characters of a set_demo reply",
                       demo_id)
    rtc = d.get("rtc")
    start = d.get("episode_start", False)
    if not isinstance(start, (bool, np.bool_)):
        raise expected(prefix + "episode_start", "true or false", start)
    carried = d.get("retarget")
    return Observation(images=images, state=state, prompt=_prompt(d.get("prompt"), prefix + "prompt", meta.limits),
                       seed=None if seed is None else int(seed), demo_id=demo_id,
                       rtc=None if rtc is None else parse_rtc(rtc, meta, prefix + "rtc"), episode_start=bool(start),
                       carried=None if carried is None else parse_carried(carried, prefix + "retarget"), sent=sent)


def parse_episode(d: Any, meta: Metadata, field: str = "demo") -> Episode:
    """Validate a demo (full or already subsampled), subsample it per meta.demo_spec and resize its images."""
    if not isinstance(d, dict):
        raise expected(field, "a map with images, state, actions, prompt", d)
    raw_images = _cameras(_require(d, "images", f"{field}.images"), f"{field}.images", meta)
    lengths = {}
    for cam in meta.cameras:
        f = f"{field}.images.{cam}"
        frames = raw_images[cam]
        if not isinstance(frames, np.ndarray) or frames.dtype != np.uint8 or frames.ndim != 4:
            raise expected(f, "uint8 frames [T,H,W,3] or [T,3,H,W]", frames)
        lengths[cam] = len(frames)
    if len(set(lengths.values())) != 1:
        raise ValidationError(f"expected the same number of frames for every camera, got {lengths}", f"{field}.images")
    arrays = {}
    for key, dim in (("state", meta.state_dim), ("actions", meta.action_dim)):
        arr = _numeric(_require(d, key, f"{field}.{key}"), f"{field}.{key}", 2, f"a matrix [T, {dim}]")
        if arr.shape[1] != dim or arr.shape[0] < 1:
            raise expected(f"{field}.{key}", f"a matrix [T, {dim}] with T >= 1{_of_robot(meta, key)}", arr)
        arrays[key] = arr
    n_frames, n_steps, n_actions = next(iter(lengths.values())), len(arrays["state"]), len(arrays["actions"])
    spec, lim = meta.demo_spec, meta.limits
    for what, n, f in (("steps", n_steps, "state"), ("frames", n_frames, "images")):
        if n > lim.max_demo_steps:
            raise ValidationError(f"expected {lim.min_demo_steps} to {lim.max_demo_steps} {what}, got {n}",
                                  f"{field}.{f}")
    subsampled = (n_frames, n_steps, n_actions) == (spec.frames, spec.states, spec.actions)
    if not subsampled:  # a full demo: one frame, one state and one action per step
        if n_actions != n_steps:
            raise ValidationError(f"expected as many actions as states ({n_steps}), got {n_actions}",
                                  f"{field}.actions")
        if n_frames != n_steps:
            raise ValidationError(
                f"expected one frame per step ({n_steps} states) or a demo subsampled to the demo_spec "
                f"({spec.frames} frames, {spec.states} states, {spec.actions} actions), got {n_frames} frames",
                f"{field}.images")
        if n_steps < lim.min_demo_steps:
            raise ValidationError(f"expected {lim.min_demo_steps} to {lim.max_demo_steps} steps, got {n_steps}",
                                  f"{field}.state")
    prompt = _prompt(d.get("prompt", ""), f"{field}.prompt", meta.limits) or ""
    calibration = _calibration(d.get("calibration"), f"{field}.calibration", meta)
    # Subsample first, so only the kept frames are converted and resized.
    demo = subsample_episode(Episode(images=dict(raw_images), state=arrays["state"], actions=arrays["actions"], prompt=prompt), meta.demo_spec)
    images, views, view_calibration = {}, {}, {}
    for cam in meta.cameras:
        f = f"{field}.images.{cam}"
        frames = demo.images[cam]
        if frames.shape[-1] != 3 and frames.shape[1] == 3:
            frames = np.moveaxis(frames, 1, -1)
        if frames.shape[-1] != 3:
            raise expected(f, "3 color channels, first or last", frames)
        if max(frames.shape[1:3]) > meta.limits.max_image_side or min(frames.shape[1:3]) < 1:
            raise expected(f, f"image sides between 1 and {meta.limits.max_image_side}", frames)
        if cam in calibration and meta.localize_size is not None:  # the localizer's view: from the frames as sent
            views[cam] = np.ascontiguousarray(resize_with_pad(frames, *meta.localize_size))
            view_calibration[cam] = pad_pixels(*frames.shape[1:3], *meta.localize_size) @ calibration[cam]
            # the model's images from the view: one demo whether it came full size or as a client's view
            frames, calibration[cam] = views[cam], view_calibration[cam]
        if cam in calibration:  # for the images as sent: now for them resized
            calibration[cam] = pad_pixels(*frames.shape[1:3], *meta.image_size) @ calibration[cam]
        images[cam] = np.ascontiguousarray(resize_with_pad(frames, *meta.image_size))
    return Episode(images=images, state=demo.state, actions=demo.actions, prompt=prompt, calibration=calibration,
                   views=views, view_calibration=view_calibration)


def _calibration(d: Any, field: str, meta: Metadata) -> dict[str, np.ndarray]:
    """A demo's optional {camera: [3, 4] projection} (§5.2), as float64."""
    if d is None:
        return {}
    if not isinstance(d, dict):
        raise expected(field, f"a map of camera name to a [3, 4] projection, cameras {list(meta.cameras)}", d)
    out = {}
    for cam, value in d.items():
        if cam not in meta.cameras:
            raise ValidationError(f"unknown camera {cam!r}; this model's cameras are {list(meta.cameras)}",
                                  f"{field}.{cam}", code="unknown_camera")
        p = _numeric(value, f"{field}.{cam}", 2, "a [3, 4] projection matrix")
        if p.shape != (3, 4):
            raise expected(f"{field}.{cam}", "a [3, 4] projection matrix", p)
        p = np.asarray(value, dtype=np.float64)
        # finite (_numeric) but degenerate: no pinhole camera; every localization on it would divide by zero
        if not p.any():
            raise ValidationError("expected a [3, 4] pinhole projection, got all zeros", f"{field}.{cam}")
        rank, left = np.linalg.matrix_rank(p), np.linalg.matrix_rank(p[:, :3])
        if rank < 3 or left < 3:
            raise ValidationError(
                f"expected a [3, 4] pinhole projection (rank 3, its left [3, 3] block invertible), got rank {rank} "
                f"with a left block of rank {left}", f"{field}.{cam}")
        out[cam] = p
    return out


def parse_request(d: Any, meta: Metadata) -> Request:
    """A frame without "op" is an infer request (openpi clients send plain observation dicts)."""
    if not isinstance(d, dict):
        raise expected("frame", "a map (an observation, or a control message with 'op')", d)
    op = d.get(OP_KEY)
    if op is None:
        return Infer(parse_observation(d, meta))
    spec = op_named(op)
    if spec is None:
        raise ValidationError(f"unknown op {op!r}; expected one of {', '.join(map(repr, OPS))}", OP_KEY,
                              code="unknown_op")
    return spec.request.from_frame(d, meta)


def request_id_of(d: Any) -> str | None:
    """A request's optional "request_id" (§6.1), echoed in its reply or error; None when it has none."""
    rid = d.get(REQUEST_ID_KEY) if isinstance(d, dict) else None
    if rid is None:
        return None
    if not isinstance(rid, str) or not 1 <= len(rid) <= MAX_REQUEST_ID_CHARS:
        raise expected(REQUEST_ID_KEY, f"a string of 1 to {MAX_REQUEST_ID_CHARS} characters", rid)
    return rid


def make_set_demo(episode: Episode) -> dict[str, Any]:
    return {OP_KEY: "set_demo", "demo": episode.to_wire(views=True)}


def error_text(err: ContextFlowError, request_id: str | None = None) -> str:
    """The error text frame: JSON, so an openpi client shows it and ours parses it; with the request's id, if any."""
    body = err.to_dict()
    if request_id is not None:
        body[REQUEST_ID_KEY] = request_id
    return json.dumps(body)


def parse_error_text(text: str) -> ContextFlowError:
    try:
        body = json.loads(text)["error"]
        return ContextFlowError(str(body["message"]), field=body.get("field"), code=str(body["code"]))
    except (ValueError, KeyError, TypeError):
        return ContextFlowError(text, code="internal")

