"""Training: in-context sampler, normalization stats, trainer (datasets are read by `contextflow.datasets`).

    from contextflow.datasets import open_dataset
    from contextflow.train import Trainer, get_recipe
    reader = open_dataset("path/to/lerobot_or_libero")      # episodes as protocol Episodes
    Trainer(path, "ckpt", get_recipe("cpu"), split="paper").train()

Heavy imports (torch; pyarrow, PyAV, h5py in contextflow.datasets) happen in the submodules that need them.
`open_dataset`, `EpisodeStore`, `FeatureMap` and `DatasetError` are contextflow.datasets', re-exported.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

__all__ = ["DatasetError", "EpisodeStore", "FeatureMap", "InContextSampler", "TaskSplit", "TrainConfig", "Trainer",
           "get_recipe", "load_split", "open_dataset"]

_HOMES = {"DatasetError": "..datasets", "EpisodeStore": "..datasets", "open_dataset": "..datasets",
          "FeatureMap": "..datasets", "InContextSampler": ".sampler", "TaskSplit": ".split", "load_split": ".split",
          "TrainConfig": ".recipes", "get_recipe": ".recipes", "Trainer": ".trainer"}


def __getattr__(name: str):
    if name in _HOMES:
        import importlib

        return getattr(importlib.import_module(_HOMES[name], __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


if TYPE_CHECKING:  # pragma: no cover
    from ..datasets import DatasetError, EpisodeStore, FeatureMap, open_dataset
    from .recipes import TrainConfig, get_recipe
    from .sampler import InContextSampler
    from .split import TaskSplit, load_split
    from .trainer import Trainer
