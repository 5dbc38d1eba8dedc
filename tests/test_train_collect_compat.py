"""The training reader reads what `contextflow-collect`'s LeRobot v3.0 writer writes (the LIBERO names, PNG in
parquet), and trains on it."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from contextflow.protocol import Episode
from contextflow.train.datasets import open_dataset
from train_fixtures import make_episodes

writer_mod = pytest.importorskip("contextflow.sim_clients.lerobot_writer")
pytest.importorskip("pyarrow")


def test_reads_the_collect_writer_dataset_and_trains(tmp_path):
    src = make_episodes(tasks=2, per_task=2, length=9, size=(40, 40))
    with writer_mod.LeRobotWriter(tmp_path / "ds", fps=10) as w:
        for e in src:
            w.add_episode(Episode(images=e.images, state=e.state, actions=e.actions, prompt=e.task))
    reader = open_dataset(tmp_path / "ds")
    assert reader.version == "v3.0" and reader.features.name == "libero"
    assert [e.task for e in reader.episodes] == [e.task for e in src]
    for i, e in enumerate(src):
        ep = reader.episode(i)
        np.testing.assert_array_equal(ep.state, e.state)
        np.testing.assert_array_equal(ep.actions, e.actions)
        np.testing.assert_array_equal(ep.images["wrist_image"], e.images["wrist_image"])

    from contextflow.train.recipes import get_recipe
    from contextflow.train.trainer import Trainer

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        result = Trainer(tmp_path / "ds", tmp_path / "out", get_recipe("tiny", steps=2, batch_size=2, save_every=2),
                         split="none", progress=False).train()
    finally:
        torch.set_num_threads(threads)
    assert result.step == 2 and (tmp_path / "out" / "model.safetensors").is_file()
