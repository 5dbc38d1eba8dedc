"""Datasets: the one home of LeRobot v2.x / v3.0 reading and writing and LIBERO hdf5 reading, as protocol `Episode`s.

    from contextflow.datasets import open_dataset, read_episodes, LeRobotWriter
    reader = open_dataset("path/to/lerobot_or_libero")     # what contextflow-train reads: reader.episode(i)
    demos = read_episodes("path", task="pick up the milk")  # the same, plus Episode .npz folders; lazy
    with LeRobotWriter("out", fps=10) as w: w.add_episode(episode)

Imports protocol, numpy and, inside the functions that need them, pyarrow, PyAV, h5py and Pillow; never torch.
"""

from __future__ import annotations

from .episodes import EpisodeList, read_episodes, task_key
from .errors import DatasetError
from .features import FEATURE_MAPS, LABEL_PREFIX, SEG_ROLES, FeatureMap, get_feature_map
from .lerobot_writer import LAYOUTS, LeRobotWriter, reencode_as_video
from .reader import ConcatReader, EpisodeInfo, EpisodeReader, EpisodeStore, open_dataset

__all__ = ["ConcatReader", "DatasetError", "EpisodeInfo", "EpisodeList", "EpisodeReader", "EpisodeStore",
           "FEATURE_MAPS", "FeatureMap", "LABEL_PREFIX", "LAYOUTS", "LeRobotWriter", "SEG_ROLES", "get_feature_map",
           "open_dataset", "read_episodes", "reencode_as_video", "task_key"]
