"""bench/incontext/grasp_proxy.py's core on one real LIBERO episode: the expert's own chunk closes where the expert
did, a chunk that never closes is counted where it ends, a chunk that drifts is measured off, a replay that does not
reproduce the expert's run is refused."""

from __future__ import annotations

import importlib
from dataclasses import replace

import numpy as np
import pytest

from sim_fixtures import needs_libero

pytestmark = needs_libero


@pytest.fixture(scope="module")
def proxy():
    return importlib.import_module("bench.incontext.grasp_proxy")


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


def test_the_demo_grasp_point_of_the_experts_own_run_is_its_close(proxy, scene):
    """The reference column: an expert episode shown as the demo has its grasp point where that expert closed."""
    from contextflow.protocol import Episode

    _env, run = scene
    state = np.zeros((len(run.hand), 8), np.float32)
    state[:, :3] = run.hand
    demo = Episode({"image": np.zeros((len(run.hand), 8, 8, 3), np.uint8)}, state, run.actions, "demo")
    np.testing.assert_allclose(proxy.demo_grasp_point(demo), run.close_pos, atol=1e-5)
