"""Checkpoint folders: round trip, and clear refusals that name the file."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
import torch
from test_model_common import make_demo, make_obs

from contextflow.model import CheckpointError, NormStats, build_policy, get_config, load_checkpoint, save_checkpoint


@pytest.fixture()
def saved(tmp_path):
    c = get_config("tiny")
    stats = NormStats(np.ones(c.state_dim), np.full(c.state_dim, 2.0), np.full(c.action_dim, -1.0),
                      np.full(c.action_dim, 3.0))
    p = build_policy(c, norm_stats=stats, seed=11)
    path = tmp_path / "ckpt"
    save_checkpoint(p, path)
    return p, path


def assert_same_actions(p, q, seed: int, noise_seed: int) -> None:
    """p and q answer one random demo and observation with the same actions, bit for bit."""
    rng = np.random.default_rng(seed)
    demo, obs = make_demo(p.config, rng), make_obs(p.config, rng)
    noise = p.make_noise([noise_seed])
    np.testing.assert_array_equal(p.sample_actions([obs], [p.encode_demo(demo)], noise=noise),
                                  q.sample_actions([obs], [q.encode_demo(demo)], noise=noise))

def test_round_trip_gives_the_same_actions(saved):
    p, path = saved
    assert sorted(os.listdir(path)) == ["config.json", "model.safetensors", "norm_stats.json"]
    q = load_checkpoint(path)
    assert q.config == p.config and not q.training
    np.testing.assert_array_equal(q.norm_stats.action_std, p.norm_stats.action_std)
    for (k, a), (k2, b) in zip(p.state_dict().items(), q.state_dict().items()):
        assert k == k2 and torch.equal(a, b)
    assert_same_actions(p, q, seed=0, noise_seed=4)


def test_attention_paper_is_the_old_name_of_demo_obs_joint(tmp_path):
    """Configs and checkpoints written before the rename say "paper": they load as demo_obs_joint, unchanged."""
    assert get_config("tiny", attention="paper") == get_config("tiny", attention="demo_obs_joint")
    p = build_policy(get_config("tiny", attention="demo_obs_joint"), seed=2)
    save_checkpoint(p, tmp_path)
    config = json.loads((tmp_path / "config.json").read_text())
    assert config["attention"] == "demo_obs_joint"
    (tmp_path / "config.json").write_text(json.dumps({**config, "attention": "paper"}))
    q = load_checkpoint(tmp_path)
    assert q.config == p.config and q.encode_demo(make_demo(q.config, np.random.default_rng(0))).kv is None
    assert_same_actions(p, q, seed=1, noise_seed=5)


def test_retired_levers_load_at_their_no_op_values_and_are_refused_otherwise(saved):
    """config.json of a checkpoint from before the object cues were deleted (checkpoints/default's carries all four
    fields at their no-op values) loads and answers as without them; one that asks for a deleted lever (the retired
    checkpoints/cues_s8's "object_cues": true) is refused, naming the field and the commit that still has it."""
    from contextflow.model.config import RETIRED_AT, RETIRED_MODEL_FIELDS

    p, path = saved
    config = json.loads((path / "config.json").read_text())
    assert not set(RETIRED_MODEL_FIELDS) & set(config)  # new checkpoints do not write them
    (path / "config.json").write_text(json.dumps({**config, **RETIRED_MODEL_FIELDS}))
    q = load_checkpoint(path)
    assert q.config == p.config
    assert_same_actions(p, q, seed=2, noise_seed=6)
    for field, asked in (("object_cues", True), ("cue_readout", True), ("blind_actions", True), ("cue_source", "demo")):
        (path / "config.json").write_text(json.dumps({**config, **RETIRED_MODEL_FIELDS, field: asked}))
        with pytest.raises(CheckpointError, match=f"{field}.*did not pay and was deleted.*git checkout {RETIRED_AT}"):
            load_checkpoint(path)


def test_retired_training_fields_load_at_their_no_op_values_and_are_refused_otherwise():
    """A train_config.json (what --resume and the recipes' checks read) with a retired field: as for config.json."""
    from contextflow.train.recipes import RETIRED_TRAIN_FIELDS, TrainConfig

    base = TrainConfig(recipe="tiny", model="tiny").to_dict()
    assert TrainConfig.from_dict({**base, **RETIRED_TRAIN_FIELDS}) == TrainConfig.from_dict(base)
    for field, asked in (("frame_shift", 0.05), ("cue_lr_scale", 20.0), ("cue_blind", 0.5), ("cue_teacher", 1.0)):
        with pytest.raises(ValueError, match=f"TrainConfig: .*{field}.*did not pay"):
            TrainConfig.from_dict({**base, field: asked})


def test_training_config_refuses_unknown_keys_as_the_model_config_does():
    from contextflow.train.recipes import TrainConfig

    base = TrainConfig(recipe="tiny", model="tiny").to_dict()
    with pytest.raises(ValueError, match=r"TrainConfig: unknown keys \['learning_rate'\]"):
        TrainConfig.from_dict({**base, "learning_rate": 1e-3})


def test_loaded_weights_sit_in_their_own_aligned_storage(saved):
    """safetensors' views sit at the file's byte offsets (often not 64-byte aligned); loading copies each tensor."""
    _, path = saved
    tensors = list(load_checkpoint(path).state_dict().values())
    assert all(t.data_ptr() % 64 == 0 for t in tensors)
    assert len({t.untyped_storage().data_ptr() for t in tensors}) == len(tensors)


def test_checkpoint_from_disk_reproduces_the_policy_exactly_on_one_thread(saved, one_torch_thread):
    """What a served checkpoint computes is what the in-process policy computed, bit for bit: the same code path,
    one thread (no split of the reductions), and weights in storage of the same kind (issue 22)."""
    p, path = saved
    q = load_checkpoint(path)
    rng = np.random.default_rng(3)
    for batch in (1, 3):
        demos = [make_demo(p.config, rng) for _ in range(batch)]
        obs = [make_obs(p.config, rng) for _ in range(batch)]
        noise = p.make_noise(list(range(batch)))
        np.testing.assert_array_equal(p.sample_actions(obs, [p.encode_demo(d) for d in demos], noise=noise),
                                      q.sample_actions(obs, [q.encode_demo(d) for d in demos], noise=noise))


def test_missing_folder(tmp_path):
    with pytest.raises(FileNotFoundError, match="folder not found"):
        load_checkpoint(tmp_path / "nope")


@pytest.mark.parametrize("name", ["model.safetensors", "config.json", "norm_stats.json"])
def test_partial_folder_names_the_missing_file(saved, name):
    _, path = saved
    os.remove(path / name)
    with pytest.raises(CheckpointError, match=name):
        load_checkpoint(path)


def test_weights_that_do_not_match_the_config(saved, tmp_path):
    _, path = saved
    other = build_policy(get_config("tiny", variant="plain"))
    save_checkpoint(other, tmp_path / "plain")
    os.replace(tmp_path / "plain" / "model.safetensors", path / "model.safetensors")
    with pytest.raises(CheckpointError, match="model.safetensors does not match config.json"):
        load_checkpoint(path)


def test_config_with_other_sizes(saved):
    _, path = saved
    cfg = json.loads((path / "config.json").read_text())
    cfg["context"]["width"] = 48
    (path / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match="stored .* but config wants"):
        load_checkpoint(path)


@pytest.mark.parametrize("name, text, match", [
    ("config.json", "{not json", "config.json"),
    ("config.json", json.dumps({"nonsense": 1}), "unknown keys"),
    ("norm_stats.json", json.dumps({"state_mean": [0.0]}), "norm_stats.json"),
    ("model.safetensors", "garbage", "model.safetensors"),
])
def test_corrupt_files_are_refused(saved, name, text, match):
    _, path = saved
    (path / name).write_text(text)
    with pytest.raises(CheckpointError, match=match):
        load_checkpoint(path)


def test_norm_stats_of_wrong_dims_are_refused(saved):
    _, path = saved
    (path / "norm_stats.json").write_text(json.dumps(NormStats.identity(3, 3).to_dict()))
    with pytest.raises(CheckpointError, match="norm_stats.json"):
        load_checkpoint(path)
