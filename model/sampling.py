"""How a checkpoint samples: `SamplingConfig`, kept beside the weights as sampling.json (contextflow-serve's flags
override it; the server's metadata reports it as "sampling").

Training never reads these, so they are not the model's config: a checkpoint trained once serves with fewer flow
steps, another correction weight or the demo retargeted to where the objects are now without new weights. A
checkpoint without sampling.json samples with its config.json's flow_steps (the head's trained default), the RTC
defaults of model/rtc.py and no retargeting. An older config.json's correction_scale (a sampling knob kept there
before) is read as the default sampling.json overrides, with a deprecation line.

- flow_steps: Euler (or DDIM) steps per chunk.
- correction_scale: with an action prior, the learned correction's weight (0: the prior alone, 1: as trained).
- rtc_beta, rtc_jacobian: real-time chunking's defaults when a request leaves them unset (model/rtc.py).
- retarget: "off", or "localize": the demo's path is moved by how far its object and its destination moved since the
  demo, read off the first observation of each episode through the camera's calibration (retarget/localize.py,
  model/retarget.py; needs a demo sent with `calibration`, docs/PROTOCOL.md §5.2).
- prior_dwell_m, prior_track_m: the action prior's alignment dwell and the hand's metres per unit action when it
  tracks the path back (model/prior.py `prior_chunk`). Unset (null), they follow `retarget`: off, as the prior was
  trained (no dwell, the robot layout's action_m); localize, RETARGET_DWELL_M and the controller's real pace (the
  layout's step_m, robots/layout.py), since a path moved up to 15 cm is a long way back onto, and the demo's waits
  must not be replayed (docs/RESULTS.md "Objects moved").
- localize_min_score, localize_sure_score, localize_sure_margin, localize_sure_within_m: when an estimate is
  `found`, `uncertain` or `not_found` (retarget/localize.py `Trust`: the match's score, its margin over the next best
  place, its distance from the demo's position). Chosen on the confidence proxy's tuning split
  (bench/incontext/confidence_proxy.py, init states 0-19, move seed 7: no object present fell below 0.43; every
  removed object and emptied table was flagged, with 10% of present ones uncertain); docs/ROBOT.md §7.
  localize_min_destination_score: the destination's floor where it differs (unset: localize_min_score): ALOHA's
  basket, a large low tray seen from above, matches less well than a present object does (docs/aloha/README.md).
- localize_image_size: [H, W] the localizer's images (the demo's calibrated camera and an episode's first
  observation), when larger than the model's: a client sends that camera at this size where the server localizes
  (docs/PROTOCOL.md §5.2). Unset (null): the model's own image size. ALOHA's 64 px top camera is 1.4 cm a pixel on
  the table, and small objects seen from above are two pixels across (docs/aloha/README.md).
- localize_turn: also read how far the object turned about the vertical (retarget/localize.py `turn`) and turn
  what goes with it (its approach and grasp, and what is done to it in the hand) about the demo's grasp point; joint
  robots only (retarget/joints.py). ALOHA's pens lie up to 0.19 rad turned from the demo's, and a cap pulled across
  its pen's axis stays on (docs/aloha/README.md).
- on_uncertain: "use" the estimate, "replay" the demo unmoved, or "refuse" the episode's chunks (error code
  `retarget_unsure`); on_not_found: "replay" or "refuse". The reply's `retarget` says which happened.
- retarget_required: a demo sent without a calibration to a retargeting checkpoint is refused (`missing_field`
  `demo.calibration`) instead of served unmoved with a warning.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
from dataclasses import dataclass
from typing import Any

from ..robots import JointLayout, Layout, RobotLayout
from .config import MOVED_TO_SAMPLING
from .rtc import RTCConfig

SAMPLING = "sampling.json"  # beside config.json in a checkpoint folder
RETARGETS = ("off", "localize")
RETARGET_DWELL_M = 0.005  # the oracle's setting (bench/incontext/displacement.py --dwell-cm 0.5)
ON_UNCERTAIN = ("use", "replay", "refuse")
ON_NOT_FOUND = ("replay", "refuse")
log = logging.getLogger("contextflow.model")
MAX_LOCALIZE_SIDE = 1024  # px: the localizer's images (its cross-correlation is O(pixels x patch pixels))


@dataclass(frozen=True)
class SamplingConfig:
    flow_steps: int = 10
    correction_scale: float = 1.0
    rtc_beta: float = RTCConfig.beta
    rtc_jacobian: bool = RTCConfig.jacobian
    retarget: str = "off"
    prior_dwell_m: float | None = None
    prior_track_m: float | None = None
    localize_min_score: float = 0.43
    localize_sure_score: float = 0.575
    localize_sure_margin: float = 0.05
    localize_sure_within_m: float = 0.17
    localize_min_destination_score: float | None = None  # unset: localize_min_score
    localize_image_size: tuple[int, int] | None = None  # unset: the model's image size
    localize_turn: bool = False
    on_uncertain: str = "use"
    on_not_found: str = "replay"
    retarget_required: bool = False

    def __post_init__(self) -> None:
        def need(ok: bool, field: str, what: str) -> None:
            if not ok:
                raise ValueError(f"sampling {field}: expected {what}, got {getattr(self, field)!r}")

        need(isinstance(self.flow_steps, int) and not isinstance(self.flow_steps, bool) and 1 <= self.flow_steps
             <= 1000, "flow_steps", "an integer in [1, 1000]")
        for name, low, high in (("correction_scale", 0.0, 1.0), ("rtc_beta", 1e-6, 1e6), ("prior_dwell_m", 0.0, 0.1),
                                ("prior_track_m", 1e-4, 1.0), ("localize_min_score", -1.0, 1.0),
                                ("localize_sure_score", -1.0, 1.0), ("localize_sure_margin", 0.0, 2.0),
                                ("localize_sure_within_m", 0.0, 1.0), ("localize_min_destination_score", -1.0, 1.0)):
            value = getattr(self, name)
            if (name.startswith("prior_") or name == "localize_min_destination_score") and value is None:
                continue
            need(isinstance(value, (int, float)) and not isinstance(value, bool) and low <= value <= high, name,
                 f"a number in [{low:g}, {high:g}]")
        need(isinstance(self.rtc_jacobian, bool), "rtc_jacobian", "true or false")
        size = self.localize_image_size
        if size is not None:  # a JSON list: kept as a tuple (the settings are frozen and hashable)
            need(isinstance(size, (list, tuple)) and len(size) == 2 and all(
                isinstance(x, int) and not isinstance(x, bool) and 1 <= x <= MAX_LOCALIZE_SIDE for x in size),
                "localize_image_size", f"[height, width] in pixels, each in [1, {MAX_LOCALIZE_SIDE}], or null")
            object.__setattr__(self, "localize_image_size", (int(size[0]), int(size[1])))
        need(self.retarget in RETARGETS, "retarget", f"one of {', '.join(RETARGETS)}")
        need(self.localize_sure_score >= self.localize_min_score, "localize_sure_score",
             f"at least localize_min_score ({self.localize_min_score})")
        need(self.on_uncertain in ON_UNCERTAIN, "on_uncertain", f"one of {', '.join(ON_UNCERTAIN)}")
        need(self.on_not_found in ON_NOT_FOUND, "on_not_found", f"one of {', '.join(ON_NOT_FOUND)}")
        need(isinstance(self.retarget_required, bool), "retarget_required", "true or false")
        need(isinstance(self.localize_turn, bool), "localize_turn", "true or false")

    @classmethod
    def of_model(cls, config: Any) -> "SamplingConfig":
        """A model's settings with no sampling.json: its ModelConfig's flow_steps (the head's trained default)."""
        return cls(flow_steps=config.flow_steps)

    def check(self, config: Any) -> "SamplingConfig":
        """These settings, if a model of `config` (ModelConfig) can sample with them."""
        if config.action_prior == "none" and (self.correction_scale != 1.0 or self.retarget != "off"):
            raise ValueError(f"sampling: correction_scale {self.correction_scale} and retarget {self.retarget!r} "
                             "need a model with an action_prior; this one has none")
        if self.localize_turn and not isinstance(config.robot, JointLayout):
            raise ValueError("sampling localize_turn: turning the demo with its object is for a joint robot "
                             f"(retarget/joints.py); this model's robot is {getattr(config.robot, 'name', None)!r}")
        return self

    @property
    def dwell_m(self) -> float:
        if self.prior_dwell_m is not None:
            return self.prior_dwell_m
        return RETARGET_DWELL_M if self.retarget != "off" else 0.0

    def trust(self):  # noqa: ANN201 - retarget/localize.py Trust
        from ..retarget.localize import Trust

        return Trust(self.localize_min_score, self.localize_sure_score, self.localize_sure_margin,
                     self.localize_sure_within_m, self.localize_min_destination_score)

    def on(self, status: str) -> str:
        """What to do with an estimate of `status`: use it, replay the demo unmoved, or refuse."""
        return {"found": "use", "uncertain": self.on_uncertain, "not_found": self.on_not_found}[status]

    def track_m(self, layout: Layout) -> float | None:
        """The hand's metres per unit action when the prior tracks back, for a robot of `layout`; None for a joint
        robot (its prior does not track back: model/prior.py)."""
        if not isinstance(layout, RobotLayout):
            return None
        if self.prior_track_m is not None:
            return self.prior_track_m
        return layout.step_m if self.retarget != "off" else layout.action_m

    def replace(self, **changes: Any) -> "SamplingConfig":
        """These settings with `changes` (None values are left out: an unset command-line flag)."""
        return dataclasses.replace(self, **{k: v for k, v in changes.items() if v is not None})

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def updated(self, d: dict[str, Any], source: str = SAMPLING) -> "SamplingConfig":
        """These settings updated from a sampling.json map; an unknown key is refused, naming it."""
        if not isinstance(d, dict):
            raise ValueError(f"{source}: expected a JSON object, got {type(d).__name__}")
        known = {f.name for f in dataclasses.fields(self)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"{source}: unknown key {unknown[0]!r}; expected keys among {sorted(known)}")
        try:
            return dataclasses.replace(self, **d)
        except ValueError as exc:
            raise ValueError(f"{source}: {exc}") from exc


def load_sampling(folder: str | os.PathLike, config: Any, stored: dict[str, Any]) -> SamplingConfig:
    """A checkpoint folder's sampling settings: sampling.json over the ModelConfig's (SamplingConfig.of_model) and
    over the sampling knobs an older config.json (`stored`, as read) still holds (MOVED_TO_SAMPLING)."""
    base = SamplingConfig.of_model(config)
    config_path = os.path.join(os.fspath(folder), "config.json")
    moved = {k: v for k, v in stored.items() if k in MOVED_TO_SAMPLING}
    if moved:
        log.warning("%s: %s are sampling settings now, read as sampling.json's defaults; move them to %s (deprecated "
                    "in config.json)", config_path, ", ".join(f"{k}={v!r}" for k, v in moved.items()), SAMPLING)
        base = base.updated(moved, config_path)
    path = os.path.join(os.fspath(folder), SAMPLING)
    if not os.path.isfile(path):
        return base
    try:
        with open(path) as f:
            return base.updated(json.load(f), path)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from exc


def save_sampling(sampling: SamplingConfig, folder: str | os.PathLike) -> None:
    with open(os.path.join(os.fspath(folder), SAMPLING), "w") as f:
        json.dump(sampling.to_dict(), f, indent=2)
        f.write("\n")
