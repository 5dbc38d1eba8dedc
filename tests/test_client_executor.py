"""ChunkExecutor: open-loop chunks with replanning, and ACT-style temporal ensembling."""

from __future__ import annotations

import numpy as np
import pytest

from contextflow.client import ChunkExecutor

H, D = 10, 2


class CountingPolicy:
    """A plain policy: chunk k (the k-th call) holds rows 100*k + [0..H), so every action says where it came from."""

    def __init__(self) -> None:
        self.calls = 0

    def infer(self, obs: dict) -> np.ndarray:
        chunk = 100.0 * self.calls + np.arange(H, dtype=np.float32)[:, None] * np.ones(D, np.float32)
        self.calls += 1
        return chunk


def test_replans_every_n_steps():
    policy = CountingPolicy()
    ex = ChunkExecutor(policy, replan_every=4)
    got = [ex.step({})[0] for _ in range(10)]
    assert got == [0, 1, 2, 3, 100, 101, 102, 103, 200, 201]
    assert policy.calls == 3


def test_reset_starts_a_new_chunk():
    policy = CountingPolicy()
    ex = ChunkExecutor(policy, replan_every=5)
    ex.step({}), ex.step({})
    ex.reset()
    assert ex.step({})[0] == 100 and ex.t == 1


def test_plain_callable_policy():
    ex = ChunkExecutor(lambda obs: np.full((H, D), obs["v"], np.float32), replan_every=2)
    assert ex.step({"v": 3.0}).tolist() == [3.0, 3.0]
    assert ex.step({"v": 4.0}).tolist() == [3.0, 3.0]  # open loop until the next replan
    assert ex.step({"v": 5.0}).tolist() == [5.0, 5.0]


def test_temporal_ensembling_averages_overlapping_chunks():
    policy = CountingPolicy()
    ex = ChunkExecutor(policy, replan_every=1, ensemble_decay=0.0)
    # step t sees chunks k = 0..t, each predicting 100*k + (t - k): a plain mean.
    for t in range(4):
        want = np.mean([100 * k + (t - k) for k in range(t + 1)])
        assert ex.step({})[0] == pytest.approx(want)


def test_temporal_ensembling_weights_favour_old_chunks():
    policy = CountingPolicy()
    m = 0.5
    ex = ChunkExecutor(policy, replan_every=1, ensemble_decay=m)
    for _ in range(3):
        action = ex.step({})[0]
    preds = np.array([2.0, 101.0, 200.0])  # chunks 0, 1, 2 at step 2, oldest first
    w = np.exp(-m * np.arange(3))
    assert action == pytest.approx(float((w * preds).sum() / w.sum()), rel=1e-6)


def test_ensembling_forgets_chunks_that_no_longer_cover_the_step():
    policy = CountingPolicy()
    ex = ChunkExecutor(policy, replan_every=3, ensemble_decay=0.0)
    for _ in range(H + 5):
        ex.step({})
    assert all(ex.t - 1 - start < len(chunk) for start, chunk in ex._chunks)


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError):
        ChunkExecutor(CountingPolicy(), replan_every=0)
    ex = ChunkExecutor(CountingPolicy(), replan_every=H + 1)
    with pytest.raises(ValueError, match="chunk"):
        ex.step({})


@pytest.mark.parametrize("mode", ["sync", "async"])
def test_history_is_bounded_and_waits_are_still_counted(mode):
    # A robot that never resets must not grow the executor's records without bound.
    ex = ChunkExecutor(CountingPolicy(), replan_every=2, mode=mode, history=5)
    for _ in range(40):
        ex.step({})
    ex.close()
    assert len(ex.trace) == 5 and [t for t, _, _ in ex.trace] == list(range(35, 40))
    assert len(ex.switches) <= 5 and len(ex.waits) <= 5
    assert ex.wait_count >= len(ex.waits) and ex.wait_count >= 1
    if mode == "sync":  # every sync request is a wait: 20 of them
        assert ex.wait_count == 20
    with pytest.raises(ValueError, match="history"):
        ChunkExecutor(CountingPolicy(), history=0)
