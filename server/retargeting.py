"""Per-session retargeting (`--retarget localize`, model/sampling.py): the demo's path moved to where its object and
destination are in this episode's scene.

A demo sent with a camera calibration keeps a `DemoView` beside its encoding (model/localize.py): that camera's first
frame and where the demo's hand closed and opened. On a session's first observation with that demo, and on every
observation marked `episode_start`, the displacement is read off the observation's image and the session keeps its
own copy of the demo's path, moved (model/retarget.py); the encoded demo stays shared. The reply to that
observation says what was found (`retarget`, docs/PROTOCOL.md §5.1.2)."""

from __future__ import annotations

import asyncio
from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class Localized:
    key: str  # the demo (content hash) this was computed for
    cache: Any  # model DemoCache: the demo's encoding with the path moved
    estimate: dict[str, list[float]]  # {"object_m": [3], "destination_m": [3]}


def demo_view(policy: Any, episode: Any) -> Any:
    """The DemoView to keep for a demo (protocol Episode), or None: retargeting off, no calibration, no grasp."""
    if policy.sampling.retarget == "off":
        return None
    from ..model.localize import DemoView

    view = DemoView.of(episode.to_wire(), policy.config.cameras, policy.config.robot)
    if view is not None:
        _refuse_unseen(view)
    return view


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
    """On a worker thread (numpy and a few small torch ops): the moved path for the scene in `images`."""
    from ..model.retarget import retargeted

    d_obj, d_dest = view.locate(images)
    return Localized(key, retargeted(cache, d_obj, d_dest, policy.norm_stats, policy.config.robot),
                     {"object_m": [float(x) for x in d_obj], "destination_m": [float(x) for x in d_dest]})


async def session_cache(policy: Any, session: Any, cache: Any, view: Any,
                        obs: Any) -> tuple[Any, dict[str, list[float]] | None]:
    """The cache this session's observation `obs` samples with, and the estimate when it localized on it (the
    episode's first observation: `episode_start`, or the first with this demo); the demo's own cache without a view."""
    if view is None:
        return cache, None
    key, done = session.demo.key, session.localized
    if obs.episode_start or done is None or done.key != key:
        session.localized = await asyncio.to_thread(localize, policy, key, cache, view, obs.images)
        return session.localized.cache, session.localized.estimate
    return done.cache, None
