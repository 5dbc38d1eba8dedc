"""The demo cache computes exactly what re-encoding computes, and the block masks hold."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from test_model_common import make_demo, make_obs

from contextflow.model import DemoCache, build_policy, get_config
from contextflow.model.diffusion import alpha_bar
from contextflow.model.experts import ACTION, CONTEXT

MODES = ["block_causal", "demo_obs_joint"]


@pytest.fixture(scope="module", params=MODES)
def policy(request):
    return build_policy(get_config("tiny", attention=request.param))


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("variant", ["contextflow", "plain"])
def test_cached_equals_uncached(mode, variant):
    p = build_policy(get_config("tiny", attention=mode, variant=variant))
    rng = np.random.default_rng(0)
    demo, obs = make_demo(p.config, rng), make_obs(p.config, rng)
    noise = p.make_noise([7])
    cached = p.sample_actions([obs], [p.encode_demo(demo)], noise=noise)
    uncached = p.sample_actions_uncached([obs], [demo], noise=noise)
    np.testing.assert_allclose(cached, uncached, atol=1e-5, rtol=0)
    # the comparison can fail: another demo gives other actions
    other = p.sample_actions([obs], [p.encode_demo(make_demo(p.config, rng))], noise=noise)
    assert np.abs(other - cached).max() > 1e-3


def test_batch_mixing_sessions_equals_one_by_one(policy):
    cfg = policy.config
    rng = np.random.default_rng(1)
    demos = [make_demo(cfg, rng, prompt="a"), make_demo(cfg, rng, cameras=cfg.cameras[:1], prompt="bb")]
    caches = [policy.encode_demo(d) for d in demos]
    obs = [make_obs(cfg, rng), make_obs(cfg, rng, prompt=None), make_obs(cfg, rng, prompt="other words")]
    which = [0, 1, 0]  # a cache may repeat; sessions differ
    noise = policy.make_noise([1, 2, 3])
    batched = policy.sample_actions(obs, [caches[i] for i in which], noise=noise)
    for i, k in enumerate(which):
        alone = policy.sample_actions_uncached([obs[i]], [demos[k]], noise=noise[i:i + 1])
        np.testing.assert_allclose(batched[i], alone[0], atol=1e-5, rtol=0)


def test_cached_step_equals_training_forward(policy):
    """One Euler step through the cache = the one-pass D+O+S+A forward that compute_loss uses."""
    cfg = policy.config
    rng = np.random.default_rng(2)
    demo, obs = make_demo(cfg, rng), make_obs(cfg, rng)
    with torch.inference_mode():
        db = policy.collator.demos([demo])
        ob = policy.collator.observations([obs])
        kv = policy._prefix(ob, policy._encode(db))
        x, s = policy.make_noise([3]), torch.tensor([0.3])
        (h,), _ = policy.transformer([(policy.head.embed_actions(x, s), ACTION, policy.blocks[3])],
                                     torch.ones(1, cfg.action_horizon, dtype=torch.bool), past=kv, want_kv=False)
        cached = policy.head.readout(h)
        d, dm = policy.embed_demo(db)
        full = policy.predict_full(d, dm, ob, db.prompt_tokens, db.prompt_mask, x, s)
    torch.testing.assert_close(cached, full, atol=1e-5, rtol=0)


def _full_kv(policy, demo, obs, actions):
    """Per-layer keys of one pass over D+O+S+A, and the token counts of D, O."""
    with torch.inference_mode():
        db, ob = policy.collator.demos([demo]), policy.collator.observations([obs])
        d, dm = policy.embed_demo(db)
        o, om = policy.embed_observation(ob, db.prompt_tokens, db.prompt_mask)
        st = policy.head.embed_state(ob.state)
        a = policy.head.embed_actions(actions, torch.tensor([0.5]))
        segs = [(d, CONTEXT, policy.blocks[0]), (o, CONTEXT, policy.blocks[1]), (st, ACTION, policy.blocks[2]),
                (a, ACTION, policy.blocks[3])]
        valid = torch.cat([dm, om, torch.ones(1, 1 + a.shape[1], dtype=torch.bool)], 1)
        _, kv = policy.transformer(segs, valid)
    return kv, d.shape[1], o.shape[1]


def test_prefix_does_not_depend_on_action_tokens(policy):
    cfg = policy.config
    rng = np.random.default_rng(3)
    demo, obs = make_demo(cfg, rng), make_obs(cfg, rng)
    kv1, nd, no = _full_kv(policy, demo, obs, policy.make_noise([1]))
    kv2, _, _ = _full_kv(policy, demo, obs, policy.make_noise([2]))
    prefix = nd + no + 1  # D, O and S
    for k1, k2 in zip(kv1.keys, kv2.keys):
        torch.testing.assert_close(k1[:, :, :prefix], k2[:, :, :prefix], atol=0, rtol=0)
    assert (kv1.keys[-1][:, :, prefix:] - kv2.keys[-1][:, :, prefix:]).abs().max() > 1e-4  # the A part does


def test_demo_kv_does_not_change_with_observation():
    p = build_policy(get_config("tiny", attention="block_causal"))
    cfg = p.config
    rng = np.random.default_rng(4)
    demo = make_demo(cfg, rng)
    cache = p.encode_demo(demo)
    before = [k.clone() for k in cache.kv.keys]
    p.sample_actions([make_obs(cfg, rng)], [cache])  # serving does not modify the session's cache
    kv_a, nd, _ = _full_kv(p, demo, make_obs(cfg, rng), p.make_noise([0]))
    kv_b, _, _ = _full_kv(p, demo, make_obs(cfg, rng), p.make_noise([0]))
    for layer, k in enumerate(cache.kv.keys):
        torch.testing.assert_close(k, before[layer], atol=0, rtol=0)
        torch.testing.assert_close(kv_a.keys[layer][:, :, :nd], kv_b.keys[layer][:, :, :nd], atol=1e-6, rtol=0)
        torch.testing.assert_close(kv_a.keys[layer][:, :, :nd], k, atol=1e-5, rtol=0)


def test_paper_mode_demo_kv_does_depend_on_observation():
    """Control for the test above: with D and O one block, D's KV sees the observation."""
    p = build_policy(get_config("tiny", attention="demo_obs_joint"))
    rng = np.random.default_rng(5)
    demo = make_demo(p.config, rng)
    kv_a, nd, _ = _full_kv(p, demo, make_obs(p.config, rng), p.make_noise([0]))
    kv_b, _, _ = _full_kv(p, demo, make_obs(p.config, rng), p.make_noise([0]))
    assert (kv_a.keys[-1][:, :, :nd] - kv_b.keys[-1][:, :, :nd]).abs().max() > 1e-4


def test_cache_holds_kv_or_tokens_and_reports_bytes():
    rng = np.random.default_rng(6)
    bc = build_policy(get_config("tiny", attention="block_causal"))
    pm = build_policy(get_config("tiny", attention="demo_obs_joint"))
    demo = make_demo(bc.config, rng)
    c_bc, c_pm = bc.encode_demo(demo), pm.encode_demo(demo)
    cfg = bc.config
    assert c_bc.kv is not None and c_bc.tokens is None
    assert c_pm.kv is None and c_pm.tokens.shape == (1, cfg.demo_tokens, cfg.context.width)
    kv_bytes = 2 * cfg.context.depth * cfg.demo_tokens * cfg.context.kv_heads * cfg.context.head_dim * 4
    assert kv_bytes < c_bc.nbytes < kv_bytes + 4096
    stacked = DemoCache.stack([c_bc, c_bc, c_bc])
    assert stacked.batch_size == 3 and stacked.nbytes > 2 * c_bc.nbytes
    with pytest.raises(ValueError, match="mixed attention"):
        DemoCache.stack([c_bc, c_pm])


@pytest.mark.parametrize("head", ["flow", "diffusion"])
def test_sampler_equals_integration_over_the_training_forward(policy, head):
    """The served path (cache, prefix once, in-place A slots) = the K-step sampler over one-pass forwards."""
    p = build_policy(policy.config.replace(head=head))
    rng = np.random.default_rng(7)
    demos = [make_demo(p.config, rng), make_demo(p.config, rng, cameras=p.config.cameras[1:])]
    obs = [make_obs(p.config, rng), make_obs(p.config, rng, prompt=None)]
    noise = p.make_noise([5, 6])
    served = p.sample_actions(obs, [p.encode_demo(d) for d in demos], noise=noise)
    with torch.inference_mode():
        db, ob = p.collator.demos(demos), p.collator.observations(obs)
        d, dm = p.embed_demo(db)
        x = p.head.sample(lambda x, s: p.predict_full(d, dm, ob, db.prompt_tokens, db.prompt_mask, x, s), noise)
    # The two paths sum in different orders (cached prefix vs one pass), so each prediction differs by float32
    # rounding; the flow head's Euler steps add those differences up (1e-5 holds them with a margin of 10x). DDIM's
    # first step divides the predicted noise by sqrt(alpha_bar(1)) (the cosine schedule's floor, about 32x), so
    # the diffusion head's answers agree only to that multiple of the same tolerance.
    gain = 1.0 if head == "flow" else float(1.0 / alpha_bar(torch.ones(1)).sqrt())
    np.testing.assert_allclose(served, p.norm_stats.unnormalize_actions(x.numpy()), atol=1e-5 * gain, rtol=0)
