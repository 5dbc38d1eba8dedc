"""Training-only heads on simulator labels (train/aux.py): a dataset written with label columns by the real writer,
the heads learn from them, a served checkpoint holds none of their weights, resume is exact, and exposing the
features leaves the action loss unchanged."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from contextflow.datasets import LABEL_PREFIX, SEG_ROLES, LeRobotWriter, open_dataset
from contextflow.model import load_checkpoint
from contextflow.protocol import Episode
from contextflow.train.aux import patch_histograms
from contextflow.train.recipes import get_recipe
from contextflow.train.sampler import collate
from contextflow.train.trainer import Trainer

pytest.importorskip("pyarrow")
pytestmark = pytest.mark.usefixtures("one_torch_thread")
TARGET = SEG_ROLES.index("target")


def labeled_episode(rng: np.random.Generator, task: int, t: int = 14, side: int = 32) -> tuple[Episode, dict]:
    """A bright square (the 'target') drifting over a dark scene; its mask and its position are the labels."""
    images = np.full((t, side, side, 3), 20, np.uint8)
    seg = np.zeros((t, side, side), np.uint8)
    r0, c0 = rng.integers(0, side - 8, size=2)
    pos = np.zeros((t, 3), np.float32)
    for k in range(t):
        r, c = (r0 + k // 4) % (side - 8), c0
        images[k, r:r + 8, c:c + 8] = 230
        seg[k, r:r + 8, c:c + 8] = TARGET
        pos[k] = [(r + 4) / side - 0.5, (c + 4) / side - 0.5, 0.0]
    ep = Episode(images={"image": images, "wrist_image": images[:, ::-1].copy()},
                 state=rng.normal(size=(t, 8)).astype(np.float32), actions=rng.uniform(-1, 1, (t, 7)),
                 prompt=f"task {task}")
    labels = {"target_pos": pos, "destination_pos": -pos, "seg.image": seg, "seg.wrist_image": seg[:, ::-1].copy()}
    return ep, labels


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("aux") / "ds"
    rng = np.random.default_rng(0)
    with LeRobotWriter(root, fps=10) as w:
        for task in range(2):
            for _ in range(3):
                ep, labels = labeled_episode(rng, task)
                w.add_episode(ep, extras={LABEL_PREFIX + k: v for k, v in labels.items()})
    return root



def test_added_label_columns_read_back_one_row_group_per_episode(tmp_path):
    """add_frame_columns (how sim_clients/relabel.py labels committed data) keeps one parquet row group per
    episode, so reading one episode's labels decodes that episode alone, not the whole file."""
    import pyarrow.parquet as pq

    from contextflow.datasets.lerobot_writer import add_frame_columns

    rng = np.random.default_rng(1)
    made = [labeled_episode(rng, task, t=10 + task) for task in range(3)]
    with LeRobotWriter(tmp_path / "plain", fps=10) as w:
        for ep, _ in made:
            w.add_episode(ep)
    add_frame_columns(tmp_path / "plain", tmp_path / "labeled",
                      {i: {LABEL_PREFIX + k: v for k, v in labels.items()} for i, (_, labels) in enumerate(made)})
    files = sorted((tmp_path / "labeled" / "data").rglob("*.parquet"))
    assert sum(pq.ParquetFile(f).metadata.num_row_groups for f in files) == 3
    reader = open_dataset(tmp_path / "labeled")
    for i, (_, labels) in enumerate(made):
        got = reader.labels(i)
        assert sorted(got) == sorted(labels)
        for k, v in labels.items():
            np.testing.assert_array_equal(got[k], v)


def aux_recipe(**kw):
    base = dict(steps=60, batch_size=8, warmup_steps=2, log_every=1, save_every=60, samples_per_demo=2, lr=2e-3,
                aux_pos=1.0, aux_role=1.0, aux_objectness=1.0)
    return get_recipe("tiny", **{**base, **kw})


def test_labels_read_back_as_written(data):
    reader = open_dataset(data)
    labels = reader.labels(0)
    assert sorted(labels) == ["destination_pos", "seg.image", "seg.wrist_image", "target_pos"]
    assert labels["seg.image"].dtype == np.uint8 and labels["seg.image"].shape == (14, 32, 32)
    assert (labels["seg.image"] == TARGET).sum(axis=(1, 2)).tolist() == [64] * 14


def test_heads_learn_the_labels_and_stay_out_of_the_served_checkpoint(data, tmp_path):
    trainer = Trainer(data, tmp_path / "out", aux_recipe(), split="none", progress=False)
    trainer.train()
    rows = trainer.history
    # the role masks are read off the vision tokens quickly; the position has to pass through the transformer
    for name, ratio in (("aux_pos", 0.8), ("aux_role", 0.3), ("aux_objectness", 0.3)):
        first, last = np.mean([r[name] for r in rows[:5]]), np.mean([r[name] for r in rows[-5:]])
        assert last < ratio * first, (name, first, last)
    with open(tmp_path / "out" / "loss.csv") as f:  # the curve keeps the heads' losses beside the action loss
        assert {"aux_pos", "aux_role", "aux_objectness"} <= set(f.readline().strip().split(","))
    served = load_file(str(tmp_path / "out" / "model.safetensors"))
    assert not [k for k in served if k.startswith("aux")]
    policy = load_checkpoint(tmp_path / "out")  # a plain policy: the heads are not part of it
    assert not hasattr(policy, "aux")
    state = load_file(str(tmp_path / "out" / "checkpoints" / "step_000060" / "train_state" / "weights.safetensors"))
    assert any(k.startswith("aux.") for k in state)


def test_resume_with_aux_heads_reproduces_the_uninterrupted_run(data, tmp_path):
    cfg = aux_recipe(steps=8, save_every=4)
    whole = Trainer(data, tmp_path / "a", cfg, split="none", progress=False).train()
    part = Trainer(data, tmp_path / "b", cfg, split="none", progress=False).train(stop_at=4)
    again = Trainer(data, tmp_path / "b", cfg, split="none", progress=False)
    assert again.resume() == 4
    assert part.step_losses + again.train().step_losses == whole.step_losses


def test_features_leave_the_action_loss_unchanged(data):
    trainer = Trainer(data, "unused", aux_recipe(), split="none", progress=False)
    samples = [trainer.sampler.sample(k) for k in range(4)]
    batch = collate(samples, trainer.policy.collator)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        plain = trainer.policy.compute_loss(batch)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        withf = trainer.policy.compute_loss(batch, features=True)
    assert torch.equal(plain["loss"], withf["loss"])
    cfg = trainer.policy.config
    feats = withf["features"]
    assert feats["patches"].shape == feats["obs_patches"].shape == (4, 2, cfg.vision.num_patches, cfg.context.width)
    assert feats["state"].shape == (4, cfg.action.width)


def test_patch_histograms_are_each_patchs_role_shares():
    seg = torch.zeros(1, 1, 4, 4, dtype=torch.uint8)
    seg[0, 0, :2, :2] = TARGET  # the top-left patch of a 2x2 grid is all target
    seg[0, 0, 2, 2] = TARGET  # a quarter of the bottom-right one
    h = patch_histograms(seg, (2, 2), len(SEG_ROLES))[0, 0]
    assert h[:, TARGET].tolist() == [1.0, 0.0, 0.0, 0.25] and torch.allclose(h.sum(-1), torch.ones(4))
