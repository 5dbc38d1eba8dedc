"""Inline model calls (server/batcher.py): a lone session's short calls run on the event loop thread, without the
worker's two thread handoffs; answers stay the in-process model's, batching still happens when requests pile up,
and a demo being encoded on the worker is never run alongside."""

from __future__ import annotations

import json
import threading
from pathlib import Path

import numpy as np
import pytest
from conftest import ServerProcess, expected_actions, infer_together, make_episode, make_obs

from contextflow.client import ContextFlowClient

TOL = 1e-5
LOOP, WORKER = 'contextflow_model_calls_total{thread="loop"}', 'contextflow_model_calls_total{thread="worker"}'


COUNTER = str(Path(__file__).resolve().parent / "count_model_entries.py")


@pytest.fixture(scope="module")
def inline_server(tiny_ckpt, tmp_path_factory):
    """The server, launched through tests/count_model_entries.py: `.entries()` reads how many callers were ever
    inside the model (encode_demo, sample_actions) at once, the calls so far and the threads they ran on."""
    record = tmp_path_factory.mktemp("entries") / "model_entries.json"
    # A generous threshold, so the test does not depend on how fast this machine runs the tiny model.
    srv = ServerProcess(["--ckpt", str(tiny_ckpt), "--inline-max-ms", "5000", "--batch-window-ms", "20"],
                        launcher=[COUNTER, str(record)])
    srv.entries = lambda: json.loads(record.read_text())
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
    """B keeps encoding new demos on the worker while A infers: A's calls then go to the worker (run_here finds the
    model busy) or run inline on the loop between encodings. Counted inside the server (tests/count_model_entries.py
    wraps the model's entry points): calls ran on both threads during the test, and never more than one caller was
    inside the model at once; and every answer is the in-process one."""
    ep, N = make_episode(meta, seed=60), 16
    errors: list[BaseException] = []
    stop = threading.Event()
    encoded = [0]

    def encode_demos() -> None:
        try:
            with ContextFlowClient(inline_server.url) as b:
                seed = 100
                while not stop.is_set():
                    b.set_demo(make_episode(meta, seed=seed, steps=120))
                    seed += 1
                    encoded[0] += 1
        except BaseException as exc:  # surfaced below
            errors.append(exc)

    with ContextFlowClient(inline_server.url) as a:
        a.set_demo(ep)
        for i in range(8):  # alone: the batcher's recent calls are lone and short, so A's calls are due inline
            a.infer(make_obs(meta, i), seed=i)
        before = inline_server.entries()
        encoder = threading.Thread(target=encode_demos)
        encoder.start()
        try:
            got = [a.infer(make_obs(meta, i), seed=i) for i in range(N)]
        finally:
            stop.set()
            encoder.join(60)
    assert not encoder.is_alive()
    assert not errors, errors
    for i, actions in enumerate(got):
        np.testing.assert_allclose(actions, expected_actions(tiny_policy, meta, ep, make_obs(meta, i), i), atol=TOL)
    after = inline_server.entries()
    assert after["calls"] - before["calls"] >= N + encoded[0]  # every infer and encoding went through the counter
    ran = {t: n - before["threads"].get(t, 0) for t, n in after["threads"].items()}
    ran = {t: n for t, n in ran.items() if n > 0}
    print("model calls per thread while B encoded:", ran, "encodings:", encoded[0])
    assert encoded[0] >= 2 and ran.get("MainThread", 0) >= 1 and len(ran) >= 2, (encoded, ran)  # both threads ran
    assert after["most"] == 1, f"{after['most']} callers inside the model at once: {after}"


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
