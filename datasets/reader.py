"""Datasets as protocol `Episode`s: a reader per on-disk format, `open_dataset` to pick one, `EpisodeStore` to
cache what training reads again and again.

Every reader lists its episodes (`EpisodeInfo`: task string, length) and reads, per episode, the state and action
rows (cheap: what normalization stats and the sampler need) and the camera frames (decoded, turned if the feature
map says so, resized with padding to the model's image size by protocol's `resize_with_pad`).
"""

from __future__ import annotations

import os
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..protocol import DemoSpec, Episode, frame_indices, resize_with_pad, rotate_180, subsample_episode
from .errors import DatasetError
from .features import FeatureMap


@dataclass(frozen=True)
class EpisodeInfo:
    index: int  # position in the reader, 0..N-1
    episode_index: int  # the dataset's own id (LeRobot episode_index, LIBERO demo_N's N)
    task: str  # the task's language instruction (the prompt)
    length: int  # frames


class EpisodeReader:
    """Base of the format readers. Subclasses set path, features, episodes, fps and implement the two reads."""

    path: str
    features: FeatureMap
    episodes: list[EpisodeInfo]
    fps: float | None = None
    robot_type: str | None = None
    sequential: bool = False  # images decode from the start (video): reading some frames costs the whole episode

    # -- what a subclass implements
    def low_dim(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """(state f32 [T, Ds], actions f32 [T, Da]) of episode i, in robot units."""
        raise NotImplementedError

    def raw_images(self, i: int, frames: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """{model camera: uint8 [n, H, W, 3]} at the dataset's resolution; frames None: every frame."""
        raise NotImplementedError

    def labels(self, i: int) -> dict[str, np.ndarray]:
        """Simulator labels of episode i ({name: [T, ...]}, the collector's `label.*` columns without the prefix:
        training-only supervision); {} for a dataset without them."""
        return {}

    # -- shared
    @property
    def paths(self) -> list[str]:
        return [str(self.path)]

    @property
    def cameras(self) -> tuple[str, ...]:
        return self.features.camera_names

    @property
    def tasks(self) -> list[str]:
        """Distinct tasks in order of first appearance."""
        return list(dict.fromkeys(e.task for e in self.episodes))

    def images(self, i: int, image_size: tuple[int, int] | None,
               frames: np.ndarray | None = None) -> dict[str, np.ndarray]:
        out = {}
        for cam, arr in self.raw_images(i, frames).items():
            if self.features.rotate_180:
                arr = np.ascontiguousarray(rotate_180(arr))
            if image_size is not None:
                arr = resize_with_pad(arr, int(image_size[0]), int(image_size[1]))
            out[cam] = arr
        return out

    def episode(self, i: int, image_size: tuple[int, int] | None = None,
                frames: np.ndarray | None = None) -> Episode:
        """Episode i; with `frames`, only those image frames (states and actions stay complete)."""
        state, actions = self.low_dim(i)
        return Episode(images=self.images(i, image_size, frames), state=state, actions=actions,
                       prompt=self.episodes[i].task)

    def vector_names(self, keys: tuple[str, ...]) -> list[str] | None:
        """Per-dim names of the vector these dataset keys concatenate into (the model's state or actions), when the
        dataset names every dim; else None."""
        return None

    def check_lengths(self, i: int, state: np.ndarray, actions: np.ndarray, source: str) -> None:
        n = self.episodes[i].length
        if len(state) != n or len(actions) != n:
            raise DatasetError(source, f"episode {self.episodes[i].episode_index}: metadata says {n} frames, "
                                       f"found {len(state)} states and {len(actions)} actions")


class ConcatReader(EpisodeReader):
    """Several datasets read as one (e.g. one LeRobot folder per LIBERO suite); they must agree on cameras and on
    the state and action widths. Episodes are numbered across the parts in order."""

    def __init__(self, parts: list[EpisodeReader]) -> None:
        first = parts[0]
        dims = first.low_dim(0)
        for part in parts[1:]:
            if part.cameras != first.cameras:
                raise DatasetError(part.path, f"cameras {part.cameras} differ from {first.path}'s {first.cameras}")
            s, a = part.low_dim(0)
            if (s.shape[1], a.shape[1]) != (dims[0].shape[1], dims[1].shape[1]):
                raise DatasetError(part.path, f"state/action widths {s.shape[1]}/{a.shape[1]} differ from "
                                              f"{first.path}'s {dims[0].shape[1]}/{dims[1].shape[1]}")
        self.parts, self.features, self.fps, self.robot_type = parts, first.features, first.fps, first.robot_type
        self.path = "+".join(str(p.path) for p in parts)
        self.sequential = any(p.sequential for p in parts)
        self._where = [(k, e.index) for k, p in enumerate(parts) for e in p.episodes]
        self.episodes = [EpisodeInfo(i, e.episode_index, e.task, e.length)
                         for i, e in enumerate(e for p in parts for e in p.episodes)]

    @property
    def paths(self) -> list[str]:
        return [path for part in self.parts for path in part.paths]

    def vector_names(self, keys: tuple[str, ...]) -> list[str] | None:
        names = [part.vector_names(keys) for part in self.parts]
        return names[0] if all(n == names[0] for n in names) else None  # parts that disagree name nothing

    def low_dim(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        k, j = self._where[i]
        return self.parts[k].low_dim(j)

    def raw_images(self, i: int, frames: np.ndarray | None = None) -> dict[str, np.ndarray]:
        k, j = self._where[i]
        return self.parts[k].raw_images(j, frames)

    def labels(self, i: int) -> dict[str, np.ndarray]:
        k, j = self._where[i]
        return self.parts[k].labels(j)

    def images(self, i: int, image_size: tuple[int, int] | None,
               frames: np.ndarray | None = None) -> dict[str, np.ndarray]:
        k, j = self._where[i]  # each part turns and resizes by its own feature map
        return self.parts[k].images(j, image_size, frames)


def open_dataset(path: "str | os.PathLike | list[str | os.PathLike]",
                 features: "str | FeatureMap | dict" = "auto") -> EpisodeReader:
    """A LeRobot dataset folder (meta/info.json; v2.x or v3.0) or LIBERO hdf5 (a file or a folder of them); a list
    of them is read as one (`ConcatReader`)."""
    if isinstance(path, (list, tuple)):
        if not path:
            raise DatasetError("--data", "no dataset given")
        if len(path) > 1:
            return ConcatReader([open_dataset(p, features) for p in path])
        path = path[0]
    p = Path(path)
    if not p.exists():
        raise DatasetError(p, "dataset path does not exist")
    if p.is_dir() and (p / "meta").is_dir():
        from .lerobot import LeRobotReader

        return LeRobotReader(p, features)
    if p.is_file() and p.suffix in (".hdf5", ".h5") or p.is_dir() and any(p.glob("*.hdf5")):
        from .libero_hdf5 import LiberoHdf5Reader

        return LiberoHdf5Reader(p, features)
    if p.is_dir():
        raise DatasetError(p / "meta" / "info.json",
                           "missing: not a LeRobot dataset (no meta/info.json) nor a folder of LIBERO .hdf5 files")
    raise DatasetError(p, "not a dataset: expected a LeRobot folder or a LIBERO .hdf5 file")


class _LRU:
    """A byte-budgeted least-recently-used cache."""

    def __init__(self, budget_bytes: int) -> None:
        self.budget = budget_bytes
        self.items: OrderedDict = OrderedDict()
        self.nbytes = 0

    def get(self, key):
        if key in self.items:
            self.items.move_to_end(key)
            return self.items[key][0]
        return None

    def put(self, key, value, nbytes: int) -> None:
        if nbytes > self.budget:
            return
        self.items[key] = (value, nbytes)
        self.nbytes += nbytes
        while self.nbytes > self.budget:
            _, (_, n) = self.items.popitem(last=False)
            self.nbytes -= n


def _episode_nbytes(ep: Episode) -> int:
    return sum(a.nbytes for a in ep.images.values()) + ep.state.nbytes + ep.actions.nbytes


class EpisodeStore:
    """What the sampler reads, cached: every episode's states/actions (small, kept), whole decoded episodes and
    subsampled demos (LRU within `cache_bytes`). Images come at `image_size` (the model's)."""

    def __init__(self, reader: EpisodeReader, image_size: tuple[int, int] | None,
                 cache_bytes: int = 4 << 30) -> None:
        self.reader = reader
        self.image_size = None if image_size is None else (int(image_size[0]), int(image_size[1]))
        self._low: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._episodes = _LRU(cache_bytes * 5 // 8)
        self._demos = _LRU(cache_bytes // 4)
        self._labels = _LRU(cache_bytes // 8)

    @property
    def episodes(self) -> list[EpisodeInfo]:
        return self.reader.episodes

    def low_dim(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        if i not in self._low:
            self._low[i] = self.reader.low_dim(i)
        return self._low[i]

    def episode(self, i: int) -> Episode:
        ep = self._episodes.get(i)
        if ep is None:
            state, actions = self.low_dim(i)
            ep = Episode(self.reader.images(i, self.image_size), state, actions, self.reader.episodes[i].task)
            self._episodes.put(i, ep, _episode_nbytes(ep))
        return ep

    def labels(self, i: int) -> dict[str, np.ndarray]:
        """Episode i's simulator labels (reader.labels), cached."""
        out = self._labels.get(i)
        if out is None:
            out = self.reader.labels(i)
            self._labels.put(i, out, sum(a.nbytes for a in out.values()))
        return out

    def demo(self, i: int, spec: DemoSpec) -> Episode:
        """Episode i as the model's demo: protocol's `subsample_episode`, decoding only the frames it keeps."""
        key = (i, spec)
        demo = self._demos.get(key)
        if demo is None:
            state, actions = self.low_dim(i)
            full = self._episodes.get(i) or (self.episode(i) if self.reader.sequential else None)
            if full is None:  # decode only the demo's frames: the same ones subsample_episode keeps
                idx = frame_indices(self.reader.episodes[i].length, spec.frames)
                full = Episode(self.reader.images(i, self.image_size, idx), state, actions,
                               self.reader.episodes[i].task)
            demo = subsample_episode(full, spec)
            self._demos.put(key, demo, _episode_nbytes(demo))
        return demo
