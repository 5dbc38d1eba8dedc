"""The training reader reads what `contextflow-collect`'s LeRobot v3.0 writer writes (the LIBERO names, PNG in
parquet), and trains on it."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from contextflow.datasets import LeRobotWriter, open_dataset, read_episodes, reencode_as_video
from contextflow.protocol import Episode
from train_fixtures import make_episodes

pytest.importorskip("pyarrow")


def test_reads_the_collect_writer_dataset_and_trains(tmp_path):
    src = make_episodes(tasks=2, per_task=2, length=9, size=(40, 40))
    from contextflow.sim_clients.libero import LiberoEnv  # the names contextflow-collect writes for LIBERO

    names = {"state": LiberoEnv.state_names, "actions": LiberoEnv.action_names}
    with LeRobotWriter(tmp_path / "ds", fps=10, robot_type="panda", names=names) as w:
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
    # what the vectors mean travels from the dataset into the checkpoint's record (contextflow-serve publishes it)
    import json

    record = json.loads((tmp_path / "out" / "train_config.json").read_text())["dataset"]
    assert record == {"fps": 10.0, "robot_type": "panda", "state_names": list(LiberoEnv.state_names),
                      "action_names": list(LiberoEnv.action_names)}
    with pytest.raises(ValueError, match="names"):  # a name list that does not fit the vector is refused
        LeRobotWriter(tmp_path / "bad", fps=10, names={"state": ["x"]}).add_episode(
            Episode(images=src[0].images, state=src[0].state, actions=src[0].actions, prompt="t"))


def _smooth_episode(k: int, n: int, task: str) -> Episode:
    """Frames like a render (a static textured scene, a moving object), which is what lossy video is for."""
    yy, xx = np.mgrid[0:48, 0:48]
    texture = np.random.default_rng(100 + k).normal(0, 12, (48, 48, 3))  # fixed across frames, as a table's grain
    frames = []
    for t in range(n):
        img = np.stack([xx * 4, yy * 4, np.full_like(xx, 90 + 10 * k)], -1).astype(np.float64) + texture
        box = (np.abs(xx - 10 - 2 * t) < 6) & (np.abs(yy - 24) < 6)
        img[box] = (220, 30, 40)
        frames.append(np.clip(img, 0, 255).astype(np.uint8))
    images = {"image": np.stack(frames), "wrist_image": np.stack(frames)[:, ::-1].copy()}
    rng = np.random.default_rng(k)
    return Episode(images=images, state=rng.normal(size=(n, 8)), actions=rng.normal(size=(n, 7)), prompt=task)


def test_video_dataset_reads_back_close_to_the_frames_and_is_far_smaller(tmp_path):
    src = [_smooth_episode(k, 12 + 3 * k, f"task {k % 2}") for k in range(4)]
    with LeRobotWriter(tmp_path / "png", fps=10) as w:
        for e in src:
            w.add_episode(e)
    info = reencode_as_video(tmp_path / "png", tmp_path / "video", progress=False)
    assert info["video_path"] and info["features"]["image"]["dtype"] == "video"
    reader = open_dataset(tmp_path / "video")  # the training reader, as for any LeRobot video dataset
    assert reader.version == "v3.0" and [e.task for e in reader.episodes] == [e.prompt for e in src]
    for i, e in enumerate(src):
        ep = reader.episode(i)
        np.testing.assert_array_equal(ep.state, e.state)
        np.testing.assert_array_equal(ep.actions, e.actions)
        for cam in ("image", "wrist_image"):
            assert ep.images[cam].shape == e.images[cam].shape
            err = np.abs(ep.images[cam].astype(int) - e.images[cam].astype(int))
            assert err.mean() < 3.0, (i, cam, err.mean())  # every frame in place: the episode starts line up
    size = lambda root: sum(p.stat().st_size for p in root.rglob("*") if p.is_file())  # noqa: E731
    png_bytes = size(tmp_path / "png" / "data") - size(tmp_path / "video" / "data")  # the images' share
    assert size(tmp_path / "video" / "videos") < 0.5 * png_bytes
    demos = read_episodes(tmp_path / "video")  # what contextflow-eval --demo-from reads: the same reader
    assert demos.prompts == [e.prompt for e in src]
    np.testing.assert_array_equal(demos[1].state, src[1].state)
