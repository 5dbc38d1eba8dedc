"""LIBERO's own demos: one hdf5 file per task, `data/demo_N/obs/<key>` and `data/demo_N/actions`.

The task's language comes from `data.attrs["problem_info"]` (JSON, `language_instruction`), else from the file
name (`..._demo.hdf5`, words joined by underscores, a leading `SCENE` prefix dropped). Pass one file or a folder of
them (a suite). Only plain numeric datasets are read: nothing is ever unpickled.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from .errors import DatasetError
from .features import FeatureMap, resolve
from .reader import EpisodeInfo, EpisodeReader


def _task_from_name(path: Path) -> str:
    stem = re.sub(r"_demo$", "", path.stem)
    words = stem.split("_")
    while words and words[0].isupper():  # KITCHEN_SCENE3_turn_on_the_stove -> turn on the stove
        words = words[1:]
    return " ".join(words) or path.stem


def _language(data, path: Path) -> str:
    raw = data.attrs.get("problem_info")
    if raw is not None:
        if isinstance(raw, bytes):
            raw = raw.decode("utf-8", "replace")
        try:
            info = json.loads(str(raw))
        except json.JSONDecodeError as exc:
            raise DatasetError(path, f"data.attrs['problem_info'] is not valid JSON ({exc})") from exc
        text = info.get("language_instruction") if isinstance(info, dict) else None
        if isinstance(text, list):
            text = " ".join(map(str, text))
        if text:
            return " ".join(str(text).split())
    return _task_from_name(path)


def _demo_number(name: str) -> int:
    m = re.fullmatch(r"demo_(\d+)", name)
    return int(m.group(1)) if m else -1


class LiberoHdf5Reader(EpisodeReader):
    def __init__(self, path: str | Path, features: "str | FeatureMap | dict" = "auto") -> None:
        import h5py

        p = Path(path)
        self.path = str(p)
        files = sorted(p.glob("*.hdf5")) if p.is_dir() else [p]
        if not files:
            raise DatasetError(p, "no .hdf5 files")
        self._files = files
        self._demos: list[tuple[int, str]] = []  # (file number, demo group name)
        self.episodes = []
        available: dict[str, str] | None = None
        for fi, f in enumerate(files):
            try:
                h = h5py.File(f, "r")
            except OSError as exc:
                raise DatasetError(f, f"not a readable hdf5 file ({exc})") from exc
            with h:
                if "data" not in h or not isinstance(h["data"], h5py.Group):
                    raise DatasetError(f, "no 'data' group (expected LIBERO's data/demo_N/...)")
                data = h["data"]
                task = _language(data, f)
                names = sorted((n for n in data if _demo_number(n) >= 0), key=_demo_number)
                if not names:
                    raise DatasetError(f, "no data/demo_N groups")
                if available is None:
                    available = self._available(data[names[0]], f)
                    self.features = resolve(features, available, str(f), default_auto="libero_hdf5")
                for name in names:
                    demo = data[name]
                    if "actions" not in demo:
                        raise DatasetError(f, f"data/{name} has no 'actions'")
                    self._demos.append((fi, name))
                    self.episodes.append(EpisodeInfo(len(self.episodes), _demo_number(name), task,
                                                     int(demo["actions"].shape[0])))
        self.fps = 20.0  # LIBERO's control rate
        # LIBERO's files name no robot; theirs is the Panda (robots/libero.py), whose state is the hand's pose
        self.robot_type = "panda" if self.features.name == "libero_hdf5" else None

    @staticmethod
    def _available(demo, path: Path) -> dict[str, str]:
        import h5py

        out = {}
        groups = [demo] + ([demo["obs"]] if "obs" in demo and isinstance(demo["obs"], h5py.Group) else [])
        for g in groups:
            for key, ds in g.items():
                if not isinstance(ds, h5py.Dataset) or key in out:
                    continue
                if ds.dtype == np.uint8 and ds.ndim == 4 and ds.shape[-1] == 3:
                    out[key] = "image"
                elif ds.dtype.kind in "fiub" and ds.ndim in (1, 2):
                    out[key] = "vector"
                else:
                    out[key] = f"{ds.dtype}{list(ds.shape)}"
        if not out:
            raise DatasetError(path, "demo group holds no datasets")
        return out

    def _open(self, i: int):
        import h5py

        fi, name = self._demos[i]
        f = self._files[fi]
        try:
            h = h5py.File(f, "r")
        except OSError as exc:
            raise DatasetError(f, f"not a readable hdf5 file ({exc})") from exc
        return h, h["data"][name], f

    @staticmethod
    def _get(demo, key: str, path: Path, frames=None) -> np.ndarray:
        ds = demo[key] if key in demo else demo["obs"][key] if "obs" in demo and key in demo["obs"] else None
        if ds is None:
            raise DatasetError(path, f"{demo.name}: no dataset {key!r} (looked in the demo and its obs/)")
        if ds.dtype.kind not in "fiub":
            raise DatasetError(path, f"{demo.name}/{key}: expected numbers, got dtype {ds.dtype}")
        if frames is None:
            return ds[()]
        uniq, inverse = np.unique(np.asarray(frames, dtype=np.int64), return_inverse=True)
        return ds[uniq.tolist()][inverse]  # h5py wants increasing, unique indices

    def low_dim(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        h, demo, f = self._open(i)
        with h:
            parts = []
            for keys in (self.features.state, self.features.actions):
                cols = []
                for k in keys:
                    arr = self._get(demo, k, f).astype(np.float32)
                    cols.append(arr.reshape(len(arr), -1))
                if len({len(c) for c in cols}) > 1:
                    raise DatasetError(f, f"{demo.name}: {list(keys)} have different lengths")
                parts.append(np.concatenate(cols, axis=1))
        state, actions = parts
        self.check_lengths(i, state, actions, str(f))
        return state, actions

    def raw_images(self, i: int, frames: np.ndarray | None = None) -> dict[str, np.ndarray]:
        h, demo, f = self._open(i)
        with h:
            return {cam: np.ascontiguousarray(self._get(demo, key, f, frames))
                    for cam, key in self.features.cameras}
