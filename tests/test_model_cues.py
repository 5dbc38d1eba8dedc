"""Object cues (model/cues.py): block S's estimate of where the demo's object is, fed to the action tokens (and,
with cue_readout, to their readout). The extension starts exact (zero embedding and gain), the cached sampler equals
the re-encoding one and the training forward, the readout moves the served actions by its gain times the cues, the
layers round-trip through a checkpoint, and the config refuses the modes they cannot work in."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from test_model_common import make_demo, make_obs

from contextflow.model import build_policy, get_config, load_checkpoint, save_checkpoint
from contextflow.model.checkpoint import extend_policy
from contextflow.model.cues import CUE_DIM, CUE_UNIT_M, CueLabels, demo_anchor
from contextflow.model.normalize import NormStats
from contextflow.model.experts import ACTION

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def answers(policy, seed: int = 0, n: int = 2) -> np.ndarray:
    rng = np.random.default_rng(seed)
    demos = [make_demo(policy.config, rng) for _ in range(n)]
    obs = [make_obs(policy.config, rng) for _ in range(n)]
    return policy.sample_actions(obs, [policy.encode_demo(d) for d in demos], noise=policy.make_noise(list(range(n))))


def with_live_cues(policy):
    """The cue embedding (and readout gain) at random values (they start at zero), so the estimate moves the
    actions."""
    torch.manual_seed(5)
    with torch.no_grad():
        layers = [policy.cues.embed] + ([policy.cues.readout.gain] if policy.cues.readout is not None else [])
        for layer in layers:
            layer.weight.normal_(0, 0.5)
            layer.bias.normal_(0, 0.5)
    return policy


def cued_config(readout: bool):
    return get_config("tiny", object_cues=True, cue_readout=readout)


@pytest.mark.parametrize("readout", [False, True])
def test_extending_a_policy_with_cues_leaves_its_answers_bit_identical(readout):
    plain = build_policy("tiny", seed=1)
    cued = extend_policy(plain, object_cues=True, cue_readout=readout)
    assert cued.config.object_cues and cued.cues is not None and plain.cues is None
    assert (cued.cues.readout is not None) == readout
    np.testing.assert_array_equal(answers(plain), answers(cued))
    assert not np.array_equal(answers(plain), answers(with_live_cues(cued)))  # ... until the embedding moves
    with pytest.raises(ValueError, match="drops cues"):
        extend_policy(cued, object_cues=False, cue_readout=False)


def test_the_readout_moves_served_actions_by_its_gain_times_the_cues():
    """With the gain's bias B alone (weight zero, embedding zero) the velocity gains B @ cues, so a one-step sampler's
    chunk moves by exactly B @ (c1 - c0) in normalized units: the path a cue takes to the actions served. (With more
    steps the shifted chunk is also the next step's input, so the shift is no longer exact.)"""
    policy = build_policy(get_config("tiny", object_cues=True, cue_readout=True, flow_steps=1), seed=3)
    p = policy.config.pad_dim
    gain = torch.randn(p, CUE_DIM)
    with torch.no_grad():
        policy.cues.readout.gain.bias.copy_(gain.flatten())
    c0, c1 = torch.zeros(1, CUE_DIM), torch.randn(1, CUE_DIM)

    def served(cues):
        policy.cues.forward = lambda state_out: cues.expand(len(state_out), -1)  # the estimate replaced (oracle)
        try:
            return answers(policy, n=1)[0]
        finally:
            del policy.cues.forward

    shift = (served(c1) - served(c0)) / (policy.norm_stats.action_std + 1e-6)
    want = (gain @ c1[0])[: policy.config.action_dim].numpy()
    np.testing.assert_allclose(shift, np.broadcast_to(want, shift.shape), atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("readout", [False, True])
def test_cached_sampling_equals_re_encoding_with_live_cues(readout):
    policy = with_live_cues(build_policy(cued_config(readout), seed=2))
    rng = np.random.default_rng(3)
    demos = [make_demo(policy.config, rng) for _ in range(2)]
    obs = [make_obs(policy.config, rng) for _ in range(2)]
    noise = policy.make_noise([0, 1])
    cached = policy.sample_actions(obs, [policy.encode_demo(d) for d in demos], noise=noise)
    fresh = policy.sample_actions_uncached(obs, demos, noise=noise)
    np.testing.assert_allclose(cached, fresh, atol=1e-5, rtol=0)


@pytest.mark.parametrize("readout", [False, True])
def test_training_forward_equals_the_cached_step_and_teacher_cues_feed_the_labels(readout):
    """compute_loss's predict (O+S, then A against their KV) is the cached sampler's step; with every sample
    taught, the action tokens get the labels instead of the estimate, so the loss changes; the cue loss is the
    estimate's error against the labels."""
    policy = with_live_cues(build_policy(cued_config(readout), seed=2))
    cfg, rng = policy.config, np.random.default_rng(4)
    demo, obs = make_demo(cfg, rng), make_obs(cfg, rng)
    actions = rng.normal(size=(cfg.action_horizon, cfg.action_dim)).astype(np.float32)
    batch = policy.collator.training([obs], [actions], [demo], [0])
    target = torch.randn(1, CUE_DIM)
    taught = CueLabels(target, torch.tensor([True]), torch.tensor([True]))
    untaught = CueLabels(target, torch.tensor([True]), torch.tensor([False]))
    torch.manual_seed(0)
    est = policy.compute_loss(batch, cues=untaught)
    torch.manual_seed(0)
    none = policy.compute_loss(batch)
    torch.manual_seed(0)
    label = policy.compute_loss(batch, cues=taught)
    assert torch.equal(est["loss"], none["loss"])  # untaught samples run on the estimate, as serving does
    assert not torch.allclose(est["loss"], label["loss"])
    assert float(none["cue_loss"].detach()) == 0.0 and float(est["cue_loss"].detach()) > 0
    torch.testing.assert_close(est["cue_loss"], label["cue_loss"])  # the estimate is the same either way

    # one Euler step through the serving cache = the training forward's prediction
    with torch.no_grad():
        db, ob = policy.collator.demos([demo]), policy.collator.observations([obs])
        kv, cues = policy._prefix(ob, policy._encode(db))
        x, s = policy.make_noise([3]), torch.tensor([0.3])
        (h,), _ = policy.transformer([(policy._action_tokens(x, s, policy._cue_bias(cues)), ACTION, policy.blocks[3])],
                                     torch.ones(1, cfg.action_horizon, dtype=torch.bool), past=kv, want_kv=False)
        d, dm = policy.embed_demo(db)
        predict, _ = policy._predict_with_cues(policy._demo_kv(d, dm), ob, db.prompt_tokens, db.prompt_mask, None, None)
        torch.testing.assert_close(policy._readout(h, cues), predict(x, s), atol=1e-5, rtol=0)


def test_blind_action_tokens_train_as_they_sample():
    """A `blind` row's training prediction is the cached sampler's step with `blind_actions` (the current scene
    hidden from the action tokens, S's entry recomputed without it), and differs from the sighted one."""
    policy = with_live_cues(build_policy(cued_config(True), seed=2))
    cfg, rng = policy.config, np.random.default_rng(6)
    demo, obs = make_demo(cfg, rng), make_obs(cfg, rng)
    target = torch.randn(1, CUE_DIM)
    x, s = policy.make_noise([3]), torch.tensor([0.3])
    with torch.no_grad():
        db, ob = policy.collator.demos([demo]), policy.collator.observations([obs])
        d, dm = policy.embed_demo(db)

        def trained(blind: bool) -> torch.Tensor:
            cues = CueLabels(target, torch.tensor([True]), torch.tensor([False]), torch.tensor([blind]))
            predict, _ = policy._predict_with_cues(policy._demo_kv(d, dm), ob, db.prompt_tokens, db.prompt_mask,
                                                   cues, None)
            return predict(x, s)

        def sampled(blind: bool) -> torch.Tensor:
            policy.blind_actions = blind
            try:
                kv, cues = policy._prefix(ob, policy._encode(db))
            finally:
                policy.blind_actions = False
            (h,), _ = policy.transformer([(policy._action_tokens(x, s, policy._cue_bias(cues)), ACTION, policy.blocks[3])],
                                         torch.ones(1, cfg.action_horizon, dtype=torch.bool), past=kv, want_kv=False)
            return policy._readout(h, cues)

        torch.testing.assert_close(trained(True), sampled(True), atol=1e-5, rtol=0)
        torch.testing.assert_close(trained(False), sampled(False), atol=1e-5, rtol=0)
        assert (trained(True) - trained(False)).abs().max() > 1e-3


def test_blind_rows_know_the_scene_only_from_the_cues():
    """With the label fed, a blind row's prediction is the same for any current images and prompt (its state, demo
    and cues fixed): the cue is its one view of where things are. A sighted row of the same batch still sees them,
    and its prediction is the one it gets with no row blind."""
    policy = with_live_cues(build_policy(cued_config(True), seed=2))
    cfg, rng = policy.config, np.random.default_rng(8)
    demo, obs = make_demo(cfg, rng), make_obs(cfg, rng)
    other = {**make_obs(cfg, rng, prompt="put the plate away"), "state": obs["state"]}
    x, s = policy.make_noise([3, 4]), torch.tensor([0.3, 0.6])
    target = torch.randn(2, CUE_DIM)
    with torch.no_grad():
        db = policy.collator.demos([demo, demo])
        d, dm = policy.embed_demo(db)

        def predict(o: dict, blind: list[bool]) -> torch.Tensor:
            cues = CueLabels(target, torch.tensor([True, True]), torch.tensor([True, True]), torch.tensor(blind))
            ob = policy.collator.observations([o, o])
            fn, _ = policy._predict_with_cues(policy._demo_kv(d, dm), ob, db.prompt_tokens, db.prompt_mask, cues, None)
            return fn(x, s)

        torch.testing.assert_close(predict(obs, [True, False])[0], predict(other, [True, False])[0], atol=1e-5, rtol=0)
        assert (predict(obs, [True, False])[1] - predict(other, [True, False])[1]).abs().max() > 1e-3
        torch.testing.assert_close(predict(obs, [True, False])[1], predict(obs, [False, False])[1], atol=1e-5, rtol=0)


def test_demo_anchor_is_the_hand_at_the_first_close_and_the_next_open():
    stats = NormStats(np.full(4, 0.5, np.float32), np.full(4, 2.0, np.float32), np.zeros(2, np.float32),
                      np.full(2, 3.0, np.float32))
    state = np.zeros((6, 4), np.float32)
    state[:, :3] = np.arange(18).reshape(6, 3)
    grip = np.array([-1, -1, 1, 1, -1, -1], np.float32)  # closes at step 2, opens at step 4
    actions = np.stack([np.zeros(6, np.float32), grip], 1)
    never = np.stack([np.zeros(6, np.float32), -np.ones(6, np.float32)], 1)

    def anchor(a: np.ndarray) -> np.ndarray:
        norm = lambda x, m, sd: torch.from_numpy((x - m) / (sd + 1e-6))[None]  # noqa: E731  DemoBatch's rows
        return demo_anchor(norm(state, stats.state_mean, stats.state_std), torch.ones(1, 6, dtype=torch.bool),
                           norm(a, stats.action_mean, stats.action_std), torch.ones(1, 6, dtype=torch.bool),
                           stats, 2)[0].numpy()
    np.testing.assert_allclose(anchor(actions), np.r_[state[2, :3], state[4, :3]], atol=1e-4)
    np.testing.assert_allclose(anchor(never), np.r_[state[5, :3], state[5, :3]], atol=1e-4)  # no close: the end


def test_demo_cues_are_the_anchor_relative_to_the_hand_in_serving_and_training():
    """cue_source="demo": what the action tokens get is (grasp, release) - hand in CUE_UNIT_M, the same through the
    session cache, the uncached path and the training forward; moving the demo's grasp moves the answers."""
    cfg = get_config("tiny", object_cues=True, cue_readout=True, cue_source="demo")
    policy = with_live_cues(build_policy(cfg, seed=2))
    rng = np.random.default_rng(9)
    demo, obs = make_demo(cfg, rng), make_obs(cfg, rng)
    demo["actions"][:, -1] = -1.0
    demo["actions"][40:80, -1] = 1.0  # grasp at step 40, release at 80
    with torch.no_grad():
        db, ob = policy.collator.demos([demo]), policy.collator.observations([obs])
        kv, cues = policy._prefix(ob, policy._encode(db))
        want = np.r_[demo["state"][40, :3], demo["state"][80, :3]] - np.tile(obs["state"][:3], 2)
        np.testing.assert_allclose(cues[0].numpy(), want / CUE_UNIT_M, atol=1e-3)
        x, s = policy.make_noise([3]), torch.tensor([0.3])
        (h,), _ = policy.transformer([(policy._action_tokens(x, s, policy._cue_bias(cues)), ACTION, policy.blocks[3])],
                                     torch.ones(1, cfg.action_horizon, dtype=torch.bool), past=kv, want_kv=False)
        d, dm = policy.embed_demo(db)
        predict, _ = policy._predict_with_cues(policy._demo_kv(d, dm), ob, db.prompt_tokens, db.prompt_mask, None,
                                               None, policy._anchor(db))
        torch.testing.assert_close(policy._readout(h, cues), predict(x, s), atol=1e-5, rtol=0)
    noise = policy.make_noise([0])
    cached = policy.sample_actions([obs], [policy.encode_demo(demo)], noise=noise)
    np.testing.assert_allclose(policy.sample_actions_uncached([obs], [demo], noise=noise), cached, atol=1e-5)
    moved = {**demo, "state": demo["state"].copy()}
    moved["state"][40, :3] += 0.3
    assert not np.allclose(policy.sample_actions([obs], [policy.encode_demo(moved)], noise=noise), cached, atol=1e-4)


@pytest.mark.parametrize("readout", [False, True])
def test_cue_layers_round_trip_through_a_checkpoint(tmp_path, readout):
    policy = with_live_cues(build_policy(cued_config(readout), seed=2))
    save_checkpoint(policy, tmp_path / "ck")
    again = load_checkpoint(tmp_path / "ck")
    assert again.config.object_cues and again.config.cue_readout == readout
    np.testing.assert_array_equal(answers(policy), answers(again))


def test_cues_need_block_causal_attention_and_the_readout_needs_cues():
    with pytest.raises(ValueError, match="object_cues needs attention='block_causal'"):
        get_config("tiny", object_cues=True, attention="demo_obs_joint")
    for field in ("cue_readout", "blind_actions"):
        with pytest.raises(ValueError, match="cue_readout and blind_actions need object_cues"):
            get_config("tiny", **{field: True})
