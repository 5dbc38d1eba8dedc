"""`Episode`: one demonstration (images per camera, proprio states, actions, the task's prompt, and optionally the
fixed cameras' calibration)."""

from __future__ import annotations

import hashlib
import os
import zipfile
from dataclasses import dataclass, field

import numpy as np

_PREFIX, _CALIBRATION, _VIEWS = "images/", "calibration/", "views/"


@dataclass
class Episode:
    """images: {camera: uint8 [T, H, W, 3]}; state: float32 [T, Ds]; actions: float32 [T, Da]; prompt: str;
    calibration: {camera: float64 [3, 4]} for cameras that stay put (docs/PROTOCOL.md §5.2): the projection of a
    point in the frame of the state's hand position (metres, homogeneous) to a pixel (u right, v down; pixel i spans
    [i, i + 1)) of that camera's images as they are here.

    A subsampled demo keeps this shape with fewer rows; its frame count may then differ from its state count.

    views, view_calibration: where the server localizes on larger images than the model reads (metadata sampling
    `localize_image_size`, §5.2), the calibrated cameras' frames at that size and their calibration for them
    (protocol.parse_episode keeps them). On the wire (`to_wire(views=True)`) such a camera travels as its view.
    """

    images: dict[str, np.ndarray]
    state: np.ndarray
    actions: np.ndarray
    prompt: str = ""
    calibration: dict[str, np.ndarray] = field(default_factory=dict)
    views: dict[str, np.ndarray] = field(default_factory=dict)
    view_calibration: dict[str, np.ndarray] = field(default_factory=dict)
    _hash: str | None = field(default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        self.state = np.asarray(self.state, dtype=np.float32)
        self.actions = np.asarray(self.actions, dtype=np.float32)
        self.calibration = {cam: np.asarray(p, dtype=np.float64) for cam, p in self.calibration.items()}
        counts = {cam: len(frames) for cam, frames in self.images.items()}
        if len(set(counts.values())) > 1:
            raise ValueError(f"every camera needs the same number of frames, got {counts}")

    @property
    def num_frames(self) -> int:
        return len(next(iter(self.images.values()))) if self.images else 0

    @property
    def num_steps(self) -> int:
        return len(self.state)

    def to_wire(self, views: bool = False) -> dict:
        """The demo as a map (what the model encodes). With `views` (a set_demo frame's, a file's): a camera with a
        view goes at its view's size with the view's calibration (the server resizes it for the model again and
        keeps the view for its localizer)."""
        images = {**self.images, **self.views} if views else dict(self.images)
        out = {"images": images, "state": self.state, "actions": self.actions, "prompt": self.prompt}
        if self.calibration:  # absent, not empty: a demo without it is the frame it always was
            out["calibration"] = {**self.calibration, **self.view_calibration} if views else dict(self.calibration)
        return out

    def content_hash(self) -> str:
        """sha256 over everything the model sees: equal demos share one encoded cache on the server."""
        if self._hash is None:
            h = hashlib.sha256()
            for cam in sorted(self.images):
                arr = np.ascontiguousarray(self.images[cam])
                h.update(f"{cam}|{arr.dtype.str}|{arr.shape}|".encode())
                h.update(memoryview(arr).cast("B"))
            for arr in (self.state, self.actions):
                arr = np.ascontiguousarray(arr)
                h.update(f"{arr.dtype.str}|{arr.shape}|".encode())
                h.update(memoryview(arr).cast("B"))
            h.update(self.prompt.encode("utf-8"))
            for cam in sorted(self.calibration):  # none: the hash a demo had before calibrations existed
                arr = np.ascontiguousarray(self.calibration[cam])
                h.update(f"{_CALIBRATION}{cam}|{arr.dtype.str}|{arr.shape}|".encode())
                h.update(memoryview(arr).cast("B"))
            for cam in sorted(self.views):  # none: the hash a demo had before views existed
                for arr in (self.views[cam], self.view_calibration[cam]):
                    arr = np.ascontiguousarray(arr)
                    h.update(f"{_VIEWS}{cam}|{arr.dtype.str}|{arr.shape}|".encode())
                    h.update(memoryview(arr).cast("B"))
            self._hash = h.hexdigest()
        return self._hash

    def save(self, path: str | os.PathLike) -> None:
        """Write a .npz holding only plain arrays (no pickled objects), readable with allow_pickle=False; a camera
        with a view as its view (as `to_wire`)."""
        wire = self.to_wire(views=True)
        arrays = {_PREFIX + cam: frames for cam, frames in wire["images"].items()}
        arrays.update({_CALIBRATION + cam: p for cam, p in wire.get("calibration", {}).items()})
        np.savez(path, state=self.state, actions=self.actions, prompt=np.array(self.prompt), **arrays)

    @classmethod
    def load(cls, path: str | os.PathLike) -> "Episode":
        """Raises ValueError, naming the file, for anything that is not an episode .npz (what --default-demo reports)."""
        try:
            loaded = np.load(path, allow_pickle=False)
            if not isinstance(loaded, np.lib.npyio.NpzFile):
                raise ValueError("a single .npy array, not an .npz archive")
            with loaded as npz:
                data = {k: npz[k] for k in npz.files}
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
            raise ValueError(f"{path}: not a readable episode .npz ({exc})") from exc
        missing = [k for k in ("state", "actions") if k not in data]
        if missing:
            raise ValueError(f"{path}: episode file lacks {missing} (has {sorted(data)})")
        images = {k[len(_PREFIX):]: v for k, v in data.items() if k.startswith(_PREFIX)}
        bad = [k for k, v in images.items() if v.ndim == 0]
        if bad:
            raise ValueError(f"{path}: {_PREFIX}{bad[0]} must be frames [T,H,W,3], got a 0-d array")
        prompt = str(data["prompt"]) if "prompt" in data else ""
        calibration = {k[len(_CALIBRATION):]: v for k, v in data.items() if k.startswith(_CALIBRATION)}
        bad = [k for k, v in calibration.items() if v.shape != (3, 4)]
        if bad:
            raise ValueError(f"{path}: {_CALIBRATION}{bad[0]} must be a [3, 4] projection, got shape "
                             f"{list(calibration[bad[0]].shape)}")
        try:
            return cls(images=images, state=data["state"], actions=data["actions"], prompt=prompt,
                       calibration=calibration)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{path}: not a valid episode ({exc})") from exc
