"""The batcher's one guard against non-finite actions (issue 24): a row that comes out NaN gets its documented
error, the other rows of the same model call get their answers, and nothing is retried."""

from __future__ import annotations

import asyncio
import logging

import numpy as np
import pytest
import torch
from conftest import make_episode, make_obs

from contextflow.protocol import ContextFlowError, parse_episode, parse_observation
from contextflow.server.batcher import Batcher, ModelWorker
from contextflow.server.metrics import Metrics

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_a_non_finite_row_fails_alone_without_a_retry(tiny_policy, meta, caplog):
    policy = tiny_policy
    demos = [parse_episode(make_episode(meta, seed=s).to_wire(), meta) for s in (1, 2, 3)]
    caches = [policy.encode_demo(d.to_wire()) for d in demos]
    poisoned = policy.encode_demo(demos[1].to_wire())
    poisoned.kv.keys = [torch.full_like(k, float("nan")) for k in poisoned.kv.keys]  # what a demo beyond the
    # model's range leaves in its KV (set_demo refuses such an encoding; this one goes straight to the batcher)
    caches[1] = poisoned
    observations = [parse_observation(make_obs(meta, i), meta).to_model(d.prompt) for i, d in enumerate(demos)]
    expected = [policy.sample_actions([o], [c], noise=policy.make_noise([7]))[0]
                for o, c in zip(observations, caches) if c is not poisoned]

    async def run() -> list:
        worker, metrics = ModelWorker(), Metrics()
        calls = []
        original = policy.sample_actions

        def counted(*args, **kwargs):  # the real model call, counted
            calls.append(len(args[0]))
            return original(*args, **kwargs)

        batcher = Batcher(policy, worker, metrics, window_ms=200, max_batch=16, could_join=lambda: 3)
        batcher.start()
        policy.sample_actions = counted
        try:
            return await asyncio.gather(*(batcher.infer(o, c, 7) for o, c in zip(observations, caches)),
                                        return_exceptions=True), calls
        finally:
            del policy.sample_actions
            await batcher.stop()
            worker.shutdown()

    with caplog.at_level(logging.ERROR, logger="contextflow.server"):
        results, calls = asyncio.run(run())
    assert calls == [3]  # one model call for the three, no one-by-one retry
    assert isinstance(results[1], ContextFlowError) and results[1].code == "internal", results[1]
    for got, want in zip((results[0], results[2]), expected):
        actions, timing = got
        assert timing["batch_size"] == 3
        np.testing.assert_allclose(actions, want, atol=1e-5)  # batched: to float tolerance
    assert not any("retrying" in r.getMessage() for r in caplog.records)
