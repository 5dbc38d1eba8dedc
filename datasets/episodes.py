"""Episodes from anything this project reads, as protocol `Episode`s: where demonstrations come from for
`contextflow-eval --demo-from` and for a robot's own scripts.

`read_episodes(source)` takes a folder of `Episode` .npz files (`contextflow-collect --npz`), one .npz file, a
LeRobot dataset (v2.x or v3.0; cameras as PNG in parquet or as video) or LIBERO hdf5 demos (a file or a folder of
them). Datasets go through `open_dataset`, the reader `contextflow-train` uses, so both read the same layouts.
Task strings are known up front; an episode's frames are decoded only when it is indexed.
"""

from __future__ import annotations

import os
import zipfile
from collections.abc import Sequence
from pathlib import Path
from typing import Callable

from ..protocol import Episode
from .errors import DatasetError
from .features import FeatureMap
from .reader import open_dataset

EXPECTED = ("expected a folder of Episode .npz files (contextflow-collect --npz), an .npz file, a LeRobot dataset "
            "folder (meta/info.json; v2.x or v3.0) or LIBERO .hdf5 demos (a file or a folder of them)")


def task_key(text: str) -> str:
    """A task string as matched everywhere (demos, `--tasks`, training splits): case, underscores, runs of spaces
    and a trailing period do not matter: "put_the_bowl_on_the_plate" (LIBERO's file-name style) is "Put the bowl on
    the plate."."""
    return " ".join(str(text).lower().replace("_", " ").split()).rstrip(" .")


class EpisodeList(Sequence):
    """Episodes of one source, decoded when indexed (finding one demo per task decodes one episode per task)."""

    def __init__(self, source: str, prompts: list[str], load: Callable[[int], Episode],
                 indices: list[int] | None = None) -> None:
        self.source = source
        self._all_prompts, self._load = prompts, load
        self._indices = list(range(len(prompts))) if indices is None else list(indices)

    @property
    def prompts(self) -> list[str]:
        """Each episode's task string, in order (read from metadata: nothing is decoded)."""
        return [self._all_prompts[k] for k in self._indices]

    def __len__(self) -> int:
        return len(self._indices)

    def __getitem__(self, k):
        if isinstance(k, slice):
            return self.select(range(len(self))[k])
        return self._load(self._indices[k])

    def select(self, positions) -> "EpisodeList":
        """The episodes at these positions (of this list), still undecoded."""
        return EpisodeList(self.source, self._all_prompts, self._load, [self._indices[k] for k in positions])

    def with_task(self, task: str) -> "EpisodeList":
        want = task_key(task)
        return self.select([k for k, p in enumerate(self.prompts) if task_key(p) == want])

    def __repr__(self) -> str:
        return f"EpisodeList({self.source!r}, {len(self)} episodes)"


def _load_npz(path: Path) -> Episode:
    try:
        return Episode.load(path)
    except (ValueError, OSError, KeyError, zipfile.BadZipFile) as exc:
        problem = str(exc).removeprefix(f"{path}: ")
        raise DatasetError(path, f"not a readable Episode .npz ({problem})") from exc


def read_episodes(source: "str | os.PathLike", task: str | None = None,
                  features: "str | FeatureMap | dict" = "auto") -> EpisodeList:
    """The episodes at `source` (see the module doc for what it may be), optionally only those of one task (matched
    by `task_key`). `features` picks a dataset's cameras, state and actions as for `open_dataset`. Raises
    `DatasetError` (a ValueError naming the path and what was expected) for anything it cannot read."""
    p = Path(source)
    if not p.exists():
        raise DatasetError(p, f"does not exist ({EXPECTED})")
    is_lerobot = p.is_dir() and (p / "meta").is_dir()
    if p.is_file() and p.suffix == ".npz":
        npz = [p]
    elif p.is_dir() and not is_lerobot:
        npz = sorted(p.glob("*.npz"))
    else:
        npz = []
    if npz:
        episodes = [_load_npz(f) for f in npz]
        out = EpisodeList(str(p), [e.prompt for e in episodes], episodes.__getitem__)
    else:
        hdf5 = (p.is_file() and p.suffix in (".hdf5", ".h5")) or (p.is_dir() and any(p.glob("*.hdf5")))
        if not (is_lerobot or hdf5):
            raise DatasetError(p, f"not a dataset: {EXPECTED}")
        reader = open_dataset(p, features)
        out = EpisodeList(reader.path, [e.task for e in reader.episodes], reader.episode)
    return out if task is None else out.with_task(task)
