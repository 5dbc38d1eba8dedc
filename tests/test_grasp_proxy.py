"""bench/incontext/grasp_proxy.py's core on one real LIBERO episode: the expert's own chunk closes where the expert
did, a chunk that never closes is counted where it ends, a chunk that drifts is measured off, a replay that does not
reproduce the expert's run is refused."""

from __future__ import annotations

import importlib.util
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from sim_fixtures import needs_libero

pytestmark = needs_libero
PROXY = Path(__file__).resolve().parents[1] / "bench" / "incontext" / "grasp_proxy.py"


@pytest.fixture(scope="module")
def proxy():
    spec = importlib.util.spec_from_file_location("grasp_proxy", PROXY)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def scene(proxy):
    from contextflow.sim_clients.sims import get_sim

    sim = get_sim("libero")
    env = sim.make_env("libero_object", "0", (64, 64), render=True, render_size=64, fast_render=True)
    run = proxy.expert_until_close(env, sim.make_expert(env), 0, "0", 0)
    yield env, run
    env.close()


def test_the_experts_own_chunk_closes_where_the_expert_did(proxy, scene):
    env, run = scene
    assert run is not None and run.close_step > 40
    assert run.actions[-1, -1] > 0 and (run.actions[:-1, -1] <= 0).all()
    frames = proxy.probe_frames(run.close_step, [40, 5])
    rows = [proxy.probe(env, run, t, lambda obs, _t=t: run.actions[_t:_t + 50]) for t in frames]
    for r in rows:
        assert r["closes"] and r["close_k"] == r["offset"] and r["dist_cm"] < 1e-3
    s = proxy.summarize(rows)
    assert s["close_rate"] == 1 and s["median_cm"] < 1e-3 and s["combined_median_cm"] < 1e-3


def test_a_chunk_that_never_closes_counts_by_where_it_ends(proxy, scene):
    env, run = scene
    t = run.close_step - 40
    held = proxy.probe(env, run, t, lambda obs: np.zeros((50, 7), np.float32))  # gripper 0: never a close
    assert not held["closes"] and held["close_k"] is None
    assert held["dist_cm"] > 2.0  # the hand stayed about where it was, 40 steps before the grasp
    s = proxy.summarize([held])
    assert s["close_rate"] == 0 and s["median_cm"] is None and s["combined_median_cm"] == held["dist_cm"]


def test_a_drifting_chunk_closes_off_the_grasp(proxy, scene):
    env, run = scene
    t = run.close_step - 20
    drift = run.actions[t:t + 50].copy()
    drift[:, 0] += 0.2  # +1 cm per step asked along x until the close
    row = proxy.probe(env, run, t, lambda obs: drift)
    assert row["closes"] and row["close_k"] == 20 and row["dist_cm"] > 2.0


def test_a_replay_that_misses_the_experts_run_is_refused(proxy, scene):
    env, run = scene
    moved = replace(run, hand=run.hand + np.array([0.0, 0.0, 0.01]))
    with pytest.raises(RuntimeError, match="not deterministic"):
        proxy.probe(env, moved, 3, lambda obs: run.actions[3:53])


def test_oracle_cues_are_the_labels_and_replace_the_estimate_for_one_call(proxy, scene):
    """--oracle-cues: the true cues are what training's labels say (relative positions / CUE_UNIT_M); an infer
    given them answers as a model whose estimate were them, and the next plain infer uses the estimate again."""
    import torch

    from contextflow.model import build_policy, get_config
    from contextflow.model.cues import CUE_UNIT_M
    from contextflow.protocol import Episode

    env, run = scene
    env.reset(run.index)
    labels = env.labels()
    cues = proxy.true_cues(env)
    np.testing.assert_allclose(cues, np.concatenate([labels["target_pos"], labels["destination_pos"]]) / CUE_UNIT_M,
                               atol=1e-6)
    cfg = get_config("tiny", object_cues=True, cameras=tuple(env.cameras))  # the server resizes to its images
    model = build_policy(cfg, seed=0)
    with torch.no_grad():
        model.cues.embed.weight.normal_(0, 0.5)  # a live channel (it starts closed)
    policy = proxy.InProcessPolicy(model)
    rng = np.random.default_rng(0)
    frames = 8
    policy.set_demo(Episode({c: rng.integers(0, 256, (frames, 64, 64, 3), dtype=np.uint8) for c in env.cameras},
                            rng.normal(size=(frames, 8)).astype(np.float32),
                            rng.normal(size=(frames, 7)).astype(np.float32), env.prompt))
    obs = env.observation(render=True)
    estimated = policy.infer(obs, 3)
    own = policy.estimate
    oracle = policy.infer(obs, 3, cues)
    assert not np.allclose(estimated, oracle)
    np.testing.assert_array_equal(policy.estimate, own)  # the model's own estimate is recorded under the oracle too
    shifted = cues + np.array([0.3, 0, 0.4, 0, 0, 0]) / (CUE_UNIT_M * 100)  # the object 0.5 cm off, destination exact
    assert proxy.cue_errors_cm(shifted, cues) == pytest.approx({"cue_object_cm": 0.5, "cue_destination_cm": 0.0})
    np.testing.assert_array_equal(policy.infer(obs, 3), estimated)  # the estimate is back
    given = torch.as_tensor(cues, dtype=torch.float32)[None]
    model.cues.forward = lambda state_out: given  # what "the estimate were the true cues" means
    np.testing.assert_array_equal(policy.infer(obs, 3), oracle)


def test_the_demo_grasp_point_of_the_experts_own_run_is_its_close(proxy, scene):
    """The reference column: an expert episode shown as the demo has its grasp point where that expert closed."""
    from contextflow.protocol import Episode

    _env, run = scene
    state = np.zeros((len(run.hand), 8), np.float32)
    state[:, :3] = run.hand
    demo = Episode({"image": np.zeros((len(run.hand), 8, 8, 3), np.uint8)}, state, run.actions, "demo")
    np.testing.assert_allclose(proxy.demo_grasp_point(demo), run.close_pos, atol=1e-5)


def test_move_anchor_moves_the_cached_anchors_alone(proxy):
    """--move-anchor: the session's anchors move along world x by the asked cm; the demo's KV stays as it was."""
    import torch

    from contextflow.model import build_policy, get_config
    from contextflow.protocol import Episode

    model = build_policy(get_config("tiny", object_cues=True, cue_source="demo"), seed=0)
    policy = proxy.InProcessPolicy(model)
    rng = np.random.default_rng(1)
    actions = rng.normal(size=(8, 7)).astype(np.float32)
    demo = Episode({c: rng.integers(0, 256, (8, 64, 64, 3), dtype=np.uint8) for c in model.config.cameras},
                   rng.normal(size=(8, 8)).astype(np.float32), actions, "pick it up")
    policy.set_demo(demo)
    plain = policy.cache
    policy.move_anchor = 5.0
    policy.set_demo(demo)
    np.testing.assert_allclose((policy.cache.anchor - plain.anchor).numpy(), [[0.05, 0, 0, 0.05, 0, 0]], atol=1e-6)
    assert all(torch.equal(a, b) for a, b in zip(policy.cache.kv.keys, plain.kv.keys))
