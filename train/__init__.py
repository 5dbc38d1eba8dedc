"""Training: LeRobot / LIBERO dataset readers, in-context sampler, normalization stats, trainer.

    from contextflow.train import open_dataset, Trainer, get_recipe
    reader = open_dataset("path/to/lerobot_or_libero")      # episodes as protocol Episodes
    Trainer(path, "ckpt", get_recipe("cpu"), split="paper").train()

Heavy imports (torch, pyarrow, PyAV, h5py) happen in the submodules that need them.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

__all__ = ["DatasetError", "EpisodeStore", "FeatureMap", "InContextSampler", "TaskSplit", "TrainConfig", "Trainer",
           "get_recipe", "load_split", "open_dataset"]

_HOMES = {"DatasetError": "errors", "EpisodeStore": "datasets", "open_dataset": "datasets", "FeatureMap": "features",
          "InContextSampler": "sampler", "TaskSplit": "split", "load_split": "split", "TrainConfig": "recipes",
          "get_recipe": "recipes", "Trainer": "trainer"}


def __getattr__(name: str):
    if name in _HOMES:
        import importlib

        return getattr(importlib.import_module(f".{_HOMES[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


if TYPE_CHECKING:  # pragma: no cover
    from .datasets import EpisodeStore, open_dataset
    from .errors import DatasetError
    from .features import FeatureMap
    from .recipes import TrainConfig, get_recipe
    from .sampler import InContextSampler
    from .split import TaskSplit, load_split
    from .trainer import Trainer
