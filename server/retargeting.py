"""Per-session retargeting (`--retarget localize`, model/sampling.py): the demo's path moved to where its object and
destination are in this episode's scene.

A demo sent with a camera calibration keeps a `DemoView` beside its encoding (retarget/localize.py): that camera's first
frame and where the demo's hand closed and opened, at sampling.json's `localize_image_size` where it is set (the
demo's frames and the observation's image as sent, brought to that size), else at the model's. On a session's first
observation with that demo, and on every observation marked `episode_start`, the displacement is read off the
observation's image and the session keeps its own copy of the demo's path, moved (model/retarget.py); the encoded demo
stays shared. The reply to that observation says what was found (`retarget`, docs/PROTOCOL.md §5.1.2)."""

from __future__ import annotations

import asyncio
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..retarget.joints import REACH_M


@dataclass(frozen=True)
class Localized:
    key: str  # the demo (content hash) this was computed for
    cache: Any  # model DemoCache: the demo's encoding with the path moved (the demo's own: replayed; None: refused)
    estimate: dict[str, Any]  # {"object_m": [3], "destination_m": [3], "status", "confidence", "action"}


def demo_view(policy: Any, episode: Any) -> Any:
    """The DemoView to keep for a demo (protocol Episode), or None: retargeting off, no calibration, no grasp."""
    if policy.sampling.retarget == "off":
        return None
    from ..retarget.localize import DemoView

    view = DemoView.of(episode.to_wire(views=True), policy.config.cameras, policy.config.robot)
    if view is not None:
        _refuse_unseen(view)
    return view


def uncalibrated(policy: Any, episode: Any) -> str | None:
    """For a retargeting checkpoint: the warning a demo without a calibration of any model camera gets (it will be
    replayed where it was), or None. With sampling.json retarget_required, such a demo is refused instead
    (missing_field `demo.calibration`)."""
    if policy.sampling.retarget == "off" or any(c in episode.calibration for c in policy.config.cameras):
        return None
    from ..protocol import ValidationError

    what = (f"a calibration of one of the cameras {list(policy.config.cameras)}: this checkpoint retargets the demo "
            "to where its object is (docs/PROTOCOL.md §5.2)")
    if policy.sampling.retarget_required:
        raise ValidationError(f"expected {what}; this demo has none and the server requires one (sampling.json "
                              "retarget_required)", "demo.calibration", code="missing_field")
    return f"demo.calibration: expected {what}; without one the demo is replayed where it was, not retargeted"


def _refuse_unseen(view: Any) -> None:
    """At set_demo: refused (invalid_field `demo.calibration.<camera>`) when the camera cannot see what localizing
    looks for, the demo's grasp point and its release point's foot: behind the camera (w, the projection's third
    row, is the point's depth: at most 0 behind; docs/PROTOCOL.md §5.2), or not back onto its own plane from its
    pixel (a camera at the table's height sees the plane edge-on)."""
    from ..protocol import ValidationError

    cam = view.calibration
    for name, point in (("grasp", view.grasp), ("release", np.array([*view.release[:2], view.grasp[2]]))):
        depth = float(cam.projection[2, :3] @ point + cam.projection[2, 3])
        try:
            back = cam.on_plane(cam.project(point), float(point[2])) if depth > 0 else None
        except np.linalg.LinAlgError:
            back = None
        if back is None or not np.linalg.norm(back - point) < 1e-3:
            where = (f"behind the camera (w = {depth:.3g}; w is the depth, positive in front)" if not depth > 0
                     else "on a plane the camera sees edge-on")
            raise ValidationError(
                f"expected a calibration of a camera that sees the demo's {name} point {np.round(point, 3).tolist()} "
                f"(m, where the hand {'closed' if name == 'grasp' else 'opened'}); this one has it {where}",
                f"demo.calibration.{view.camera}")


def localize(policy: Any, key: str, cache: Any, view: Any, images: dict[str, np.ndarray]) -> Localized:
    """On a worker thread (numpy and a few small torch ops): the moved path for the scene in `images`, or the demo's
    own path (or none: refused) where sampling.json says so for an estimate of that status."""
    from ..model.retarget import retargeted

    found = view.localize(images, turned=policy.sampling.localize_turn)
    status = found.status(policy.sampling.trust())
    action = policy.sampling.on(status)
    reach: list[float] = []
    if action == "use":
        moved = retargeted(cache, found.d_obj, found.d_dest, policy.norm_stats, policy.config.robot, found.yaw,
                           reach)
    else:
        moved = cache if action == "replay" else None
    return Localized(key, moved, {
        "object_m": [float(x) for x in found.d_obj], "destination_m": [float(x) for x in found.d_dest],
        **({"object_yaw_rad": found.yaw} if policy.sampling.localize_turn else {}),
        **({"reach_error_m": float(max(reach))} if reach else {}),
        "status": status, "confidence": found.confidence(),
        "action": {"use": "retargeted", "replay": "replayed", "refuse": "refused"}[action]})


def carried(policy: Any, key: str, cache: Any, estimate: Any) -> Localized:
    """The session's path for an episode localized before (protocol Carried: an earlier reply's estimate): moved,
    replayed or refused as that reply said."""
    from ..model.retarget import retargeted

    moved = {"retargeted": lambda: retargeted(cache, estimate.object_m, estimate.destination_m, policy.norm_stats,
                                              policy.config.robot, estimate.object_yaw_rad),
             "replayed": lambda: cache, "refused": lambda: None}[estimate.action]()
    return Localized(key, moved, {**estimate.to_wire(), "carried": True})


def refusal(estimate: dict[str, Any]) -> Any:
    """The error an episode whose estimate was refused answers every infer with (sampling.json on_uncertain /
    on_not_found "refuse"): the robot must not move on a guess."""
    from ..protocol import ValidationError

    c = estimate.get("confidence", {}).get("object")
    how = f"match score {c['score']:.2f}, margin {c['margin']:.2f}" if c else "as localized at the episode's start"
    return ValidationError(
        f"the localizer is {estimate['status'].replace('_', ' ')} of where the demo's object is ({how}) and this "
        f"server refuses such episodes (sampling.json on_{estimate['status']}); check that the object is in the "
        "calibrated camera's view, then start the episode again (episode_start)", "retarget", code="retarget_unsure")


async def session_cache(policy: Any, session: Any, cache: Any, view: Any,
                        obs: Any, metrics: Any = None, log: Any = None) -> tuple[Any, dict[str, Any] | None]:
    """The cache this session's observation `obs` samples with, and the estimate when it localized on it (the
    episode's first observation: `episode_start`, or the first with this demo); the demo's own cache without a view.
    An episode whose estimate was refused raises `refusal` on every observation until the next episode starts."""
    if view is None:
        return cache, None
    key, done = session.demo.key, session.localized
    fresh = obs.episode_start or done is None or done.key != key
    if fresh and not obs.episode_start and obs.carried is not None:
        # this episode was localized before (the client reconnected, or failed over to this replica): continue
        # with that estimate; localizing now, mid-episode, could find the object already in the hand
        done = session.localized = await asyncio.to_thread(carried, policy, key, cache, obs.carried)
        if log is not None:
            log.info("retarget: continuing an episode with its estimate (%s, %s), object %s m",
                     done.estimate["status"], done.estimate["action"], np.round(obs.carried.object_m[:2], 3).tolist())
    elif fresh:
        images = {view.camera: obs.view(view.camera, view.first_frame.shape[:2])}  # at the demo view's size
        done = session.localized = await asyncio.to_thread(localize, policy, key, cache, view, images)
        far = done.estimate.get("reach_error_m", 0.0) > REACH_M
        if metrics is not None:
            metrics.retarget.inc(done.estimate["status"])
            if far:
                metrics.out_of_reach.inc()
        if log is not None and far:
            log.warning("retarget: the moved path is out of the arm's reach: a gripper target missed by %.3f m (the "
                        "arm stops short there)", done.estimate["reach_error_m"])
        if log is not None:
            turned = f", turned {done.estimate['object_yaw_rad']:.3f} rad" if "object_yaw_rad" in done.estimate else ""
            log.info("retarget: %s (%s), object %s m%s, destination %s m, confidence %s", done.estimate["status"],
                     done.estimate["action"], np.round(done.estimate["object_m"][:2], 3).tolist(), turned,
                     np.round(done.estimate["destination_m"][:2], 3).tolist(), done.estimate["confidence"])
    if done.cache is None:
        raise refusal(done.estimate)
    return done.cache, done.estimate if fresh else None
