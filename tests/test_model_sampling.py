"""How a checkpoint samples (model/sampling.py): its config.json's settings unless sampling.json says otherwise, a
bad file refused naming the key, and the settings really steer sampling."""

from __future__ import annotations

import json

import numpy as np
import pytest

from contextflow.model import build_policy, load_checkpoint, save_checkpoint
from contextflow.model.checkpoint import CheckpointError
from contextflow.model.config import get_config
from contextflow.robots.libero import LAYOUT as LIBERO
from contextflow.model.sampling import SAMPLING, SamplingConfig


def sample(policy, demo_seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(demo_seed)
    c = policy.config
    demo = {"images": {cam: rng.integers(0, 256, (8, *c.image_size, 3), dtype=np.uint8) for cam in c.cameras},
            "state": rng.normal(size=(128, c.state_dim)).astype(np.float32),
            "actions": rng.normal(size=(128, c.action_dim)).astype(np.float32), "prompt": "x"}
    obs = {"images": {cam: rng.integers(0, 256, (*c.image_size, 3), dtype=np.uint8) for cam in c.cameras},
           "state": rng.normal(size=c.state_dim).astype(np.float32), "prompt": "x"}
    return policy.sample_actions([obs], [policy.encode_demo(demo)], noise=policy.make_noise([3]))[0]


def test_a_checkpoint_without_sampling_json_samples_as_its_config_says(tmp_path):
    policy = build_policy(get_config("tiny", action_prior="demo_track", robot=LIBERO), seed=2)
    save_checkpoint(policy, tmp_path / "ckpt")
    assert not (tmp_path / "ckpt" / SAMPLING).exists()
    loaded = load_checkpoint(tmp_path / "ckpt")
    assert loaded.sampling == SamplingConfig(flow_steps=10)
    assert (loaded.sampling.dwell_m, loaded.sampling.track_m(LIBERO)) == (0.0, LIBERO.action_m)  # the prior as trained
    np.testing.assert_array_equal(sample(loaded), sample(policy))


def test_an_older_config_json_correction_scale_is_the_sampling_default(tmp_path, caplog):
    """correction_scale moved from config.json to sampling.json: a checkpoint written before still loads, its
    config.json value read as the default (once, said), sampling.json over it; a new save writes it to sampling.json."""
    policy = build_policy(get_config("tiny", action_prior="demo_track", robot=LIBERO), seed=2)
    policy.set_sampling(policy.sampling.replace(correction_scale=0.5))
    save_checkpoint(policy, tmp_path / "new")
    assert json.loads((tmp_path / "new" / SAMPLING).read_text())["correction_scale"] == 0.5
    assert "correction_scale" not in json.loads((tmp_path / "new" / "config.json").read_text())
    old = tmp_path / "old"
    save_checkpoint(build_policy(get_config("tiny", action_prior="demo_track", robot=LIBERO), seed=2), old)
    config = json.loads((old / "config.json").read_text())
    (old / "config.json").write_text(json.dumps({**config, "correction_scale": 0.5}))
    with caplog.at_level("WARNING", logger="contextflow.model"):
        loaded = load_checkpoint(old)
    assert loaded.sampling == SamplingConfig(flow_steps=10, correction_scale=0.5)
    assert [r.getMessage() for r in caplog.records if "correction_scale=0.5" in r.getMessage()
            and "deprecated" in r.getMessage()], caplog.text
    np.testing.assert_array_equal(sample(loaded), sample(policy))
    (old / SAMPLING).write_text(json.dumps({"correction_scale": 0.0}))
    assert load_checkpoint(old).sampling.correction_scale == 0.0  # sampling.json over config.json
    (old / "config.json").write_text(json.dumps({**config, "correction_scale": 3}))
    with pytest.raises(CheckpointError, match=r"config.json: sampling correction_scale: expected a number in \[0, 1\]"):
        load_checkpoint(old)


def test_sampling_json_round_trips_and_steers_the_steps_and_the_correction(tmp_path):
    policy = build_policy(get_config("tiny", action_prior="demo_track", robot=LIBERO), seed=2)
    before = sample(policy)
    policy.set_sampling(policy.sampling.replace(flow_steps=2, retarget="localize"))
    save_checkpoint(policy, tmp_path / "ckpt")
    stored = json.loads((tmp_path / "ckpt" / SAMPLING).read_text())
    assert stored["flow_steps"] == 2 and stored["retarget"] == "localize" and stored["prior_dwell_m"] is None
    loaded = load_checkpoint(tmp_path / "ckpt")
    assert loaded.sampling == policy.sampling and loaded.sampling.track_m(LIBERO) == LIBERO.step_m
    two = build_policy(get_config("tiny", action_prior="demo_track", robot=LIBERO, flow_steps=2), seed=2)
    two.set_sampling(two.sampling.replace(retarget="localize"))
    np.testing.assert_array_equal(sample(loaded), sample(two))  # the same as a model configured with 2 steps
    assert np.abs(sample(loaded) - before).max() > 1e-4
    loaded.set_sampling(loaded.sampling.replace(correction_scale=0.0))
    alone = sample(loaded)
    loaded.set_sampling(loaded.sampling.replace(flow_steps=7))
    np.testing.assert_array_equal(sample(loaded), alone)  # the prior alone: the head (and its steps) not run


@pytest.mark.parametrize("content, match", [
    ({"flow_stepz": 3}, r"unknown key 'flow_stepz'"),
    ({"correction_scale": 2}, r"correction_scale: expected a number in \[0, 1\]"),
    ({"retarget": "teleport"}, r"retarget: expected one of off, localize"),
    ([1, 2], r"expected a JSON object"),
])
def test_a_bad_sampling_json_is_refused_naming_the_file_and_the_key(tmp_path, content, match):
    save_checkpoint(build_policy(get_config("tiny", action_prior="demo_track", robot=LIBERO), seed=2), tmp_path / "ckpt")
    (tmp_path / "ckpt" / SAMPLING).write_text(json.dumps(content))
    with pytest.raises(CheckpointError, match=match) as err:
        load_checkpoint(tmp_path / "ckpt")
    assert SAMPLING in str(err.value)


def test_turning_the_demo_with_its_object_is_for_a_joint_robot():
    """sampling localize_turn: a hand robot's (LIBERO's) delta actions are moved, not turned: refused naming it."""
    policy = build_policy(get_config("tiny", action_prior="demo_track", robot=LIBERO), seed=2)
    with pytest.raises(ValueError, match="localize_turn: turning the demo with its object is for a joint robot"):
        policy.set_sampling(policy.sampling.replace(retarget="localize", localize_turn=True))
    with pytest.raises(ValueError, match="localize_turn: expected true or false"):
        SamplingConfig(localize_turn=1)


def test_retargeting_or_a_correction_scale_needs_an_action_prior():
    policy = build_policy("tiny", seed=2)
    with pytest.raises(ValueError, match="need a model with an action_prior"):
        policy.set_sampling(policy.sampling.replace(retarget="localize"))
