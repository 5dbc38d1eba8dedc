"""Training-facing API: compute_loss learns a task that only the demo reveals; shared demos are encoded once."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from test_model_common import make_demo, make_obs

from contextflow.model import build_policy, get_config

# it trains in-process: with two torch threads beside other jobs on 2 cores it ran past its timeout (conftest.py)
pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _task_batch(cfg, rng, n_tasks, per_task):
    """Each task's target chunk is a constant vector seen only in its demo's actions; observations carry no hint."""
    goals = rng.uniform(-1.5, 1.5, size=(n_tasks, cfg.action_dim)).astype(np.float32)
    demos = []
    for g in goals:
        d = make_demo(cfg, rng, cameras=(), prompt="")
        d["actions"] = np.repeat(g[None], cfg.demo_actions, 0)
        demos.append(d)
    obs = [make_obs(cfg, rng, cameras=(), prompt="do the task") for _ in range(n_tasks * per_task)]
    index = [i // per_task for i in range(n_tasks * per_task)]
    actions = [np.repeat(goals[k][None], cfg.action_horizon, 0) for k in index]
    return obs, actions, demos, index


def _eval_loss(policy, batch, seed):
    torch.manual_seed(seed)  # same s and noise for every evaluation
    with torch.no_grad():
        return float(policy.compute_loss(batch)["loss"])


def test_loss_falls_on_an_in_context_task():
    torch.manual_seed(0)
    cfg = get_config("tiny", action_horizon=8)
    p = build_policy(cfg, seed=0).train()
    opt = torch.optim.AdamW(p.parameters(), lr=3e-3)
    rng = np.random.default_rng(0)
    eval_obs, eval_actions, eval_demos, eval_index = _task_batch(cfg, rng, 8, 2)
    eval_batch = p.collator.training(eval_obs, eval_actions, eval_demos, eval_index)
    shuffled = p.collator.training(eval_obs, eval_actions, eval_demos, [(i + 1) % 8 for i in eval_index])
    before = _eval_loss(p, eval_batch, 123)
    for _ in range(100):
        batch = p.collator.training(*_task_batch(cfg, rng, 8, 2))
        loss = p.compute_loss(batch)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    after, wrong_demo = _eval_loss(p, eval_batch, 123), _eval_loss(p, shuffled, 123)
    assert after < 0.6 * before, (before, after)
    assert after < 0.7 * wrong_demo, (after, wrong_demo)  # the demo, not a prior, explains the gain


def test_shared_demo_is_encoded_once_with_the_same_loss():
    cfg = get_config("tiny")
    p = build_policy(cfg)
    rng = np.random.default_rng(1)
    demos = [make_demo(cfg, rng), make_demo(cfg, rng)]
    obs = [make_obs(cfg, rng) for _ in range(4)]
    actions = [rng.normal(size=(cfg.action_horizon, cfg.action_dim)) for _ in range(4)]
    index = [0, 1, 1, 0]
    shared = p.collator.training(obs, actions, demos, index)
    copied = p.collator.training(obs, actions, [demos[i] for i in index])
    assert shared.demos.images.shape[0] == 2 and copied.demos.images.shape[0] == 4
    torch.manual_seed(5)
    a = p.compute_loss(shared)["loss"]
    torch.manual_seed(5)
    b = p.compute_loss(copied)["loss"]
    torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)


def test_short_target_chunk_is_masked():
    cfg = get_config("tiny", head="l1")  # l1: the inputs do not see the targets, so only the loss mask matters
    p = build_policy(cfg)
    rng = np.random.default_rng(2)
    demo, obs = make_demo(cfg, rng), make_obs(cfg, rng)
    target = rng.normal(size=(10, cfg.action_dim))
    batch = p.collator.training([obs], [target], [demo])
    assert batch.action_valid[0].sum() == 10
    torch.manual_seed(0)
    a = p.compute_loss(batch)["loss"]
    batch.actions[0, 10:] = 1e3  # padded steps do not count
    torch.manual_seed(0)
    torch.testing.assert_close(p.compute_loss(batch)["loss"], a)


def test_padded_action_dims_stay_zero_in_training_and_sampling():
    """Dims past action_dim carry no noise and no velocity: training inputs and every sampling step keep them at 0
    (with noise on them and an untrained velocity, served inputs drift away from what training showed)."""
    cfg = get_config("tiny")
    assert cfg.pad_dim > cfg.action_dim
    p = build_policy(cfg, seed=3)  # random weights: an unmasked readout is nonzero on every dim
    rng = np.random.default_rng(4)
    demo, obs = make_demo(cfg, rng), make_obs(cfg, rng)
    pad = slice(cfg.action_dim, None)
    seen = []

    def recording(predict):
        def wrapped(x, s):
            seen.append(x.detach().clone())
            return predict(x, s)
        return wrapped

    batch = p.collator.training([obs], [rng.normal(size=(cfg.action_horizon, cfg.action_dim))], [demo])
    d, d_mask = p.embed_demo(batch.demos)
    full = lambda x, s: p.predict_full(d, d_mask, batch.obs, batch.demos.prompt_tokens,  # noqa: E731
                                       batch.demos.prompt_mask, x, s)
    dims = (torch.arange(cfg.pad_dim) < cfg.action_dim).float()
    p.head.loss(recording(full), batch.actions, batch.action_valid[:, :, None] * dims)
    assert seen and torch.count_nonzero(seen[0][..., pad]) == 0  # the noisy chunk the expert is trained on
    seen.clear()
    with torch.no_grad():
        out = p.head.sample(recording(full), p.make_noise([5]))
    assert len(seen) == cfg.flow_steps
    for x in seen + [out]:
        assert torch.count_nonzero(x[..., pad]) == 0
    assert torch.count_nonzero(out[..., : cfg.action_dim]) > 0
    # noise handed in from outside (the server's seeded noise) is masked the same way: garbage on its padded dims
    # (past action_dim) leaves the answer as it is, bit for bit
    cache = p.encode_demo(demo)
    noise = torch.randn(1, cfg.action_horizon, cfg.pad_dim, generator=torch.Generator().manual_seed(5))
    clean = noise.clone()
    clean[..., pad] = 0
    junk = noise.clone()
    junk[..., pad] = 1e3 * torch.randn_like(junk[..., pad])
    a = p.sample_actions([obs], [cache], noise=clean)
    assert a.shape == (1, cfg.action_horizon, cfg.action_dim)
    np.testing.assert_array_equal(p.sample_actions([obs], [cache], noise=noise), a)
    np.testing.assert_array_equal(p.sample_actions([obs], [cache], noise=junk), a)
    moved = clean.clone()  # the same garbage on a real dim does move it: the comparisons above can fail
    moved[..., 0] = 1e3
    assert np.abs(p.sample_actions([obs], [cache], noise=moved) - a).max() > 1e-3


def test_per_dim_loss_averages_to_the_loss():
    cfg = get_config("tiny")
    p = build_policy(cfg)
    rng = np.random.default_rng(6)
    obs = [make_obs(cfg, rng) for _ in range(3)]
    targets = [rng.normal(size=(n, cfg.action_dim)) for n in (cfg.action_horizon, 5, 9)]
    batch = p.collator.training(obs, targets, [make_demo(cfg, rng)], [0, 0, 0])
    out = p.compute_loss(batch)
    assert out["loss_dims"].shape == (cfg.pad_dim,) and not out["loss_dims"].requires_grad
    assert torch.count_nonzero(out["loss_dims"][cfg.action_dim:]) == 0
    torch.testing.assert_close(out["loss_dims"][: cfg.action_dim].mean(), out["loss"].detach())
