"""Per-session retargeting (`--retarget localize`, model/sampling.py): the demo's path moved to where its object and
destination are in this episode's scene.

A demo sent with a camera calibration keeps a `DemoView` beside its encoding (model/localize.py): that camera's first
frame and where the demo's hand closed and opened. On a session's first observation with that demo, and on every
observation marked `episode_start`, the displacement is read off the observation's image and the session keeps its
own copy of the demo's path, moved (model/retarget.py); the encoded demo stays shared. The reply to that
observation says what was found (`retarget`, docs/PROTOCOL.md §5.1.2)."""

from __future__ import annotations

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

    return DemoView.of(episode.to_wire(), policy.config.cameras)


def localize(policy: Any, key: str, cache: Any, view: Any, images: dict[str, np.ndarray]) -> Localized:
    """On a worker thread (numpy and a few small torch ops): the moved path for the scene in `images`."""
    d_obj, d_dest = view.locate(images)
    return Localized(key, policy.retargeted(cache, d_obj, d_dest),
                     {"object_m": [float(x) for x in d_obj], "destination_m": [float(x) for x in d_dest]})
