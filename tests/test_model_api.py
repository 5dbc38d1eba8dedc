"""The API of docs/INTERFACES.md: shapes, dtypes, units, masking, variants, input errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from test_model_common import make_demo, make_obs

from contextflow.model import NormStats, build_policy, get_config
from contextflow.model.compressor import Compressor
from contextflow.model.config import CompressorConfig


@pytest.fixture(scope="module")
def tiny():
    return build_policy("tiny")


def test_config_exposes_what_the_server_reads(tiny):
    c = tiny.config
    assert c.preset == "tiny" and c.cameras == ("image", "wrist_image") and c.attention == "block_causal"
    assert (c.demo_frames, c.demo_states, c.demo_actions) == (8, 128, 128)
    assert len(c.image_size) == 2 and c.action_horizon == 50 and c.flow_steps == 10
    assert tiny.device == torch.device("cpu")


def test_shapes_and_dtypes(tiny):
    c = tiny.config
    rng = np.random.default_rng(0)
    caches = [tiny.encode_demo(make_demo(c, rng)) for _ in range(2)]
    noise = tiny.make_noise([0, None, 5])
    assert noise.shape == (3, c.action_horizon, c.pad_dim) and noise.dtype == torch.float32
    actions = tiny.sample_actions([make_obs(c, rng) for _ in range(3)], [caches[0], caches[1], caches[0]])
    assert actions.shape == (3, c.action_horizon, c.action_dim) and actions.dtype == np.float32
    assert np.all(np.isfinite(actions))


def test_noise_is_deterministic_per_seed(tiny):
    a, b = tiny.make_noise([3, 4]), tiny.make_noise([3, 4])
    torch.testing.assert_close(a, b, atol=0, rtol=0)
    assert not torch.equal(a[0], a[1])
    assert not torch.equal(tiny.make_noise([None])[0], tiny.make_noise([None])[0])


def test_actions_come_back_in_robot_units():
    c = get_config("tiny")
    mean = np.arange(c.action_dim, dtype=np.float32) * 10 + 100
    stats = NormStats(np.zeros(c.state_dim), np.ones(c.state_dim), mean, np.zeros(c.action_dim))
    p = build_policy(c, norm_stats=stats)
    rng = np.random.default_rng(1)
    actions = p.sample_actions([make_obs(c, rng)], [p.encode_demo(make_demo(c, rng))])
    # std 0: normalized outputs scale by 1e-6, so robot-unit actions sit on the mean
    np.testing.assert_allclose(actions[0], np.broadcast_to(mean, actions[0].shape), atol=1e-3)


def test_norm_stats_dims_must_match():
    c = get_config("tiny")
    with pytest.raises(ValueError, match="norm stats dims"):
        build_policy(c, norm_stats=NormStats.identity(c.state_dim + 1, c.action_dim))


def test_fully_masked_camera_gives_no_nan(tiny):
    c = tiny.config
    rng = np.random.default_rng(2)
    one_cam = c.cameras[:1]
    cache = tiny.encode_demo(make_demo(c, rng, cameras=one_cam))
    actions = tiny.sample_actions([make_obs(c, rng, cameras=one_cam), make_obs(c, rng, cameras=())],
                                  [cache, cache])
    assert np.all(np.isfinite(actions))
    assert not torch.isnan(cache.kv.keys[0]).any()


def test_compressor_fully_masked_input_keeps_queries_finite():
    torch.manual_seed(0)
    comp = Compressor(CompressorConfig(layers=4, width=16, queries=4, heads=2), 16, 16)
    x = torch.randn(2, 10, 16)
    mask = torch.ones(2, 10, dtype=torch.bool)
    mask[1] = False
    out = comp(x, mask)
    assert torch.isfinite(out).all()
    # a fully masked row is the same for any input content; a padded position changes nothing
    torch.testing.assert_close(out[1], comp(torch.randn(2, 10, 16), mask)[1])
    mask2 = mask.clone()
    mask2[0, -1] = False
    x2 = x.clone()
    x2[0, -1] = 1e3
    torch.testing.assert_close(comp(x, mask2)[0], comp(x2, mask2)[0])


def test_prompt_falls_back_to_demo_prompt(tiny):
    c = tiny.config
    rng = np.random.default_rng(3)
    cache = tiny.encode_demo(make_demo(c, rng, prompt="stack the cups"))
    obs = make_obs(c, rng, prompt=None)
    noise = tiny.make_noise([9])
    without = tiny.sample_actions([obs], [cache], noise=noise)
    same = tiny.sample_actions([dict(obs, prompt="stack the cups")], [cache], noise=noise)
    other = tiny.sample_actions([dict(obs, prompt="open the drawer")], [cache], noise=noise)
    np.testing.assert_allclose(without, same, atol=1e-6)
    assert np.abs(other - same).max() > 1e-4


@pytest.mark.parametrize("overrides", [dict(variant="plain"), dict(head="l1"), dict(head="diffusion"),
                                       dict(variant="text_only"), dict(variant="plain", attention="demo_obs_joint"),
                                       dict(variant="text_only", attention="demo_obs_joint")])
def test_variants_build_run_and_train(overrides):
    p = build_policy(get_config("tiny", **overrides))
    c = p.config
    rng = np.random.default_rng(4)
    demo = make_demo(c, rng)
    cache = p.encode_demo(demo)
    noise = p.make_noise([1])
    obs = make_obs(c, rng)
    a = p.sample_actions([obs], [cache], noise=noise)
    assert a.shape == (1, c.action_horizon, c.action_dim) and np.all(np.isfinite(a))
    np.testing.assert_allclose(a, p.sample_actions_uncached([obs], [demo], noise=noise), atol=1e-5, rtol=0)
    p.train()
    batch = p.collator.training([obs, make_obs(c, rng)], [rng.normal(size=(c.action_horizon, c.action_dim))] * 2,
                                [demo], [0, 0])
    loss = p.compute_loss(batch)["loss"]
    loss.backward()
    assert torch.isfinite(loss) and p.head.action_out.parameters().__next__().grad is not None
    if c.variant == "text_only":
        assert cache.nbytes < 1024  # nothing of the demo but its prompt


@pytest.mark.parametrize("bad, match", [
    (lambda o: o["images"].update(image=np.zeros((8, 8, 3), np.uint8)), "observation.images.image"),
    (lambda o: o["images"].update(image=np.zeros((32, 32, 3), np.float32)), "uint8"),
    (lambda o: o["images"].update(top=np.zeros((32, 32, 3), np.uint8)), "unknown cameras"),
    (lambda o: o.update(state=np.full(8, np.nan, np.float32)), "NaN"),
    (lambda o: o.update(state=np.zeros(3, np.float32)), "observation.state"),
])
def test_bad_observation_refused_with_field(tiny, bad, match):
    rng = np.random.default_rng(5)
    cache = tiny.encode_demo(make_demo(tiny.config, rng))
    obs = make_obs(tiny.config, rng)
    bad(obs)
    with pytest.raises(ValueError, match=match):
        tiny.sample_actions([obs], [cache])


def test_bad_demo_refused(tiny):
    rng = np.random.default_rng(6)
    demo = make_demo(tiny.config, rng)
    demo["state"] = np.zeros((200, tiny.config.state_dim), np.float32)  # not subsampled
    with pytest.raises(ValueError, match="demo.state"):
        tiny.encode_demo(demo)
    with pytest.raises(ValueError, match="noise"):
        tiny.sample_actions([make_obs(tiny.config, rng)], [tiny.encode_demo(make_demo(tiny.config, rng))],
                            noise=torch.zeros(1, 3, 3))


def test_short_demo_is_padded_and_masked(tiny):
    c = tiny.config
    rng = np.random.default_rng(7)
    demo = make_demo(c, rng)
    short = dict(demo, state=demo["state"][:20], actions=demo["actions"][:20],
                 images={k: v[:3] for k, v in demo["images"].items()})
    obs = make_obs(c, rng)
    a = tiny.sample_actions([obs], [tiny.encode_demo(short)])
    assert np.all(np.isfinite(a))


@pytest.mark.parametrize("prior", ["none", "demo_track"])
def test_a_short_demos_padded_rows_do_not_change_the_answer(prior):
    """The rows a short demo is padded with (frames, states, actions past its end) are masked out everywhere: the
    demo tokens, the compressors, and the action prior's path. Filled with garbage (random pixels, states and actions
    of size 1e3) the answer at the same noise is the same, bit for bit."""
    from contextflow.robots.libero import LAYOUT

    policy = build_policy(get_config("tiny", action_prior=prior, robot=LAYOUT), seed=2)
    c = policy.config
    rng = np.random.default_rng(7)
    demo = make_demo(c, rng)
    short = dict(demo, state=demo["state"][:20], actions=demo["actions"][:20],
                 images={k: v[:3] for k, v in demo["images"].items()})
    obs, noise = make_obs(c, rng), policy.make_noise([3])
    padded = policy.collator.demos([short])  # what encode_demo encodes: zero rows past the demo's end, masked
    assert (~padded.frame_mask).any() and (~padded.state_mask).any() and (~padded.action_mask).any()
    junk = policy.collator.demos([short])
    g = np.random.default_rng(1)
    fill = lambda x, m, f: x.__setitem__(~m, torch.from_numpy(f(x[~m].shape)))  # noqa: E731
    fill(junk.images, junk.frame_mask, lambda shape: g.integers(0, 256, shape, dtype=np.uint8))
    fill(junk.state, junk.state_mask, lambda shape: g.normal(0, 1e3, shape).astype(np.float32))
    fill(junk.actions, junk.action_mask, lambda shape: g.normal(0, 1e3, shape).astype(np.float32))
    clean = policy.sample_actions([obs], [policy._encode(padded)], noise=noise)
    np.testing.assert_array_equal(clean, policy.sample_actions([obs], [policy.encode_demo(short)], noise=noise))
    np.testing.assert_array_equal(policy.sample_actions([obs], [policy._encode(junk)], noise=noise), clean)
    # the same garbage in real rows does move the answer: the comparison above can fail
    real = policy.collator.demos([short])
    real.state[0, :5] = 1e3
    real.actions[0, :5] = 1e3
    assert np.abs(policy.sample_actions([obs], [policy._encode(real)], noise=noise) - clean).max() > 1e-3
