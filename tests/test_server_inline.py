"""Inline model calls (server/batcher.py): a lone session's short calls run on the event loop thread, without the
worker's two thread handoffs; answers stay the in-process model's, batching still happens when requests pile up,
and a demo being encoded on the worker is never run alongside."""

from __future__ import annotations

import threading

import numpy as np
import pytest
from conftest import ServerProcess, expected_actions, infer_together, make_episode, make_obs

from contextflow.client import ContextFlowClient

TOL = 1e-5
LOOP, WORKER = 'contextflow_model_calls_total{thread="loop"}', 'contextflow_model_calls_total{thread="worker"}'


@pytest.fixture(scope="module")
def inline_server(tiny_ckpt):
    # A generous threshold, so the test does not depend on how fast this machine runs the tiny model.
    srv = ServerProcess(["--ckpt", str(tiny_ckpt), "--inline-max-ms", "5000", "--batch-window-ms", "20"])
    yield srv
    srv.stop()


def test_a_lone_session_runs_inline_with_the_in_process_answer(inline_server, meta, tiny_policy):
    ep = make_episode(meta, seed=41)
    loop_before = inline_server.metric(LOOP)
    with ContextFlowClient(inline_server.url) as client:
        client.set_demo(ep)
        got = [client.infer(make_obs(meta, i), seed=i) for i in range(4)]
    for i, actions in enumerate(got):
        np.testing.assert_allclose(actions, expected_actions(tiny_policy, meta, ep, make_obs(meta, i), i), atol=TOL)
    assert inline_server.metric(LOOP) - loop_before >= 3  # the first call may go to the worker: it measures


def test_requests_that_pile_up_behind_an_inline_call_are_batched(inline_server, meta):
    n = 5
    clients = [ContextFlowClient(inline_server.url) for _ in range(n)]
    try:
        for i, c in enumerate(clients):
            c.set_demo(make_episode(meta, seed=50 + i))
        alone = [c.infer(make_obs(meta, i), seed=i) for i, c in enumerate(clients)]
        sizes = []
        for _ in range(3):
            together, round_sizes = infer_together(clients, [{"obs": make_obs(meta, i), "seed": i} for i in range(n)])
            sizes += round_sizes
            for i in range(n):
                np.testing.assert_allclose(together[i], alone[i], atol=TOL)
        assert max(sizes) > 1, f"requests were never batched: {sizes}"
    finally:
        for c in clients:
            c.close()


def test_inline_calls_never_overlap_a_demo_encoding(inline_server, meta, tiny_policy):
    # B keeps encoding new demos on the worker while A infers: A's calls then go to the worker (run_here finds the
    # model busy) or run inline between encodings; either way every answer is the in-process one. (This checks the
    # answers and that nothing errors; that the lock keeps the two callers apart is not observable from outside.)
    ep = make_episode(meta, seed=60)
    errors: list[BaseException] = []
    stop = threading.Event()

    def encode_demos() -> None:
        try:
            with ContextFlowClient(inline_server.url) as b:
                seed = 100
                while not stop.is_set():
                    b.set_demo(make_episode(meta, seed=seed, steps=120))
                    seed += 1
        except BaseException as exc:  # surfaced below
            errors.append(exc)

    with ContextFlowClient(inline_server.url) as a:
        a.set_demo(ep)
        encoder = threading.Thread(target=encode_demos)
        encoder.start()
        try:
            got = [a.infer(make_obs(meta, i), seed=i) for i in range(8)]
        finally:
            stop.set()
            encoder.join(60)
    assert not errors, errors
    for i, actions in enumerate(got):
        np.testing.assert_allclose(actions, expected_actions(tiny_policy, meta, ep, make_obs(meta, i), i), atol=TOL)


def test_inline_off_keeps_every_call_on_the_worker(tiny_ckpt, meta):
    srv = ServerProcess(["--ckpt", str(tiny_ckpt), "--inline-max-ms", "0"])
    try:
        with ContextFlowClient(srv.url) as client:
            client.set_demo(make_episode(meta, seed=70))
            for i in range(3):
                client.infer(make_obs(meta, i), seed=i)
        assert srv.metric(LOOP) == 0 and srv.metric(WORKER) == 3
    finally:
        srv.stop()
