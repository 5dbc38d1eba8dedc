"""Limits: demo cache budget with LRU eviction and automatic re-send, max sessions, auth, request timeout."""

from __future__ import annotations

import time

import numpy as np
import pytest
from conftest import ServerProcess, expected_actions, make_episode, make_obs, wait_until
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from contextflow.client import Backoff, ContextFlowClient, OverloadedError, ServerTimeoutError, UnauthorizedError
from contextflow.protocol import make_set_demo, packb, parse_episode, unpackb

TOKEN = "s3cret-token"
NO_RETRY = Backoff(attempts=0)


def demo_frame(meta, seed: int) -> bytes:
    return packb(make_set_demo(parse_episode(make_episode(meta, seed=seed).to_wire(), meta)))


def raw_session(url: str, headers: dict | None = None):
    ws = connect(url, compression=None, max_size=None, additional_headers=headers, legacy=True)
    ws.recv()  # metadata
    return ws


# ------------------------------------------------------------------ cache budget + auth (one server)


@pytest.fixture(scope="module")
def demo_nbytes(tiny_policy, meta) -> int:
    from contextflow.server.demo_pool import DemoPool

    # what the server's cache counts per demo: its pool slot and the objects around its tensors
    return DemoPool(0).entry_bytes(tiny_policy.encode_demo(parse_episode(make_episode(meta, seed=0).to_wire(),
                                                                         meta).to_wire()))


@pytest.fixture(scope="module")
def server(tiny_ckpt, demo_nbytes):
    # Room for one encoded demo and a half: a second demo evicts the first.
    srv = ServerProcess(["--ckpt", str(tiny_ckpt), "--cache-bytes", str(int(demo_nbytes * 1.5)), "--auth-token", TOKEN])
    yield srv
    srv.stop()


AUTH = {"Authorization": f"Api-Key {TOKEN}"}


def test_eviction_gives_demo_evicted_until_resent(server, meta):
    a, b = raw_session(server.url, AUTH), raw_session(server.url, AUTH)
    try:
        a.send(demo_frame(meta, 1))
        assert unpackb(a.recv())["ok"]
        b.send(demo_frame(meta, 2))  # evicts a's demo (least recently used)
        assert unpackb(b.recv())["ok"]
        for _ in range(2):  # stays evicted (not "no_demo") until re-sent
            a.send(packb(make_obs(meta, 0)))
            reply = a.recv()
            assert isinstance(reply, str) and '"demo_evicted"' in reply and '"field": "demo"' in reply
        a.send(demo_frame(meta, 1))
        assert unpackb(a.recv())["cached"] is False  # it really was gone: encoded again
        a.send(packb(make_obs(meta, 0)))
        assert unpackb(a.recv())["actions"].shape == (50, 7)
    finally:
        a.close()
        b.close()
    assert server.metric("contextflow_demo_cache_evictions_total") >= 2
    assert server.metric("contextflow_demo_cache_bytes") > 0


def test_an_evicted_demo_named_by_demo_id_is_demo_evicted(server, meta):
    # An observation may name a held demo by its hash instead of set_demo on this session; once that demo is evicted
    # the answer says so (demo_evicted: send it again), where a hash never sent stays no_demo.
    a, b = raw_session(server.url, AUTH), raw_session(server.url, AUTH)
    try:
        a.send(demo_frame(meta, 21))
        key = unpackb(a.recv())["demo_id"]
        b.send(demo_frame(meta, 22))  # evicts a's demo
        assert unpackb(b.recv())["ok"]
        b.send(packb({**make_obs(meta, 0), "demo_id": key}))
        reply = b.recv()
        assert isinstance(reply, str) and '"demo_evicted"' in reply and '"field": "demo_id"' in reply, reply
        b.send(packb({**make_obs(meta, 0), "demo_id": "f" * 64}))
        reply = b.recv()
        assert isinstance(reply, str) and '"no_demo"' in reply, reply
        a.send(demo_frame(meta, 21))  # stored again: the hash works once more
        assert unpackb(a.recv())["demo_id"] == key
        b.send(packb({**make_obs(meta, 0), "demo_id": key}))
        assert unpackb(b.recv())["actions"].shape == (50, 7)
    finally:
        a.close()
        b.close()


def test_client_resends_an_evicted_demo_automatically(server, meta, tiny_policy):
    ep1, ep2, obs = make_episode(meta, seed=3), make_episode(meta, seed=4), make_obs(meta, 1)
    with ContextFlowClient(server.url, api_key=TOKEN) as c1, ContextFlowClient(server.url, api_key=TOKEN) as c2:
        c1.set_demo(ep1)
        c2.set_demo(ep2)  # evicts ep1
        evicted_before = server.metric('contextflow_errors_total{code="demo_evicted"}')
        got1 = c1.infer(obs, seed=9)  # demo_evicted -> re-send -> retry, invisibly
        got2 = c2.infer(obs, seed=9)  # and now ep2 was evicted in turn
    assert server.metric('contextflow_errors_total{code="demo_evicted"}') == evicted_before + 2
    np.testing.assert_allclose(got1, expected_actions(tiny_policy, meta, ep1, obs, 9), atol=1e-5)
    np.testing.assert_allclose(got2, expected_actions(tiny_policy, meta, ep2, obs, 9), atol=1e-5)


def test_cache_stays_within_budget(server, demo_nbytes):
    assert server.metric("contextflow_demo_cache_bytes") <= demo_nbytes * 1.5
    assert server.metric("contextflow_demo_cache_entries") == 1


@pytest.mark.parametrize("headers", [None, {"Authorization": "Api-Key wrong"}, {"Authorization": f"Basic {TOKEN}"},
                                     {"Authorization": "Bearer"}])
def test_wrong_or_missing_token_is_401_before_any_frame(server, headers):
    with pytest.raises(InvalidStatus) as info:
        connect(server.url, additional_headers=headers)
    assert info.value.response.status_code == 401
    assert b"Api-Key" in info.value.response.body


def test_client_with_wrong_token_raises_unauthorized(server):
    with pytest.raises(UnauthorizedError):
        ContextFlowClient(server.url, api_key="nope", backoff=NO_RETRY)


@pytest.mark.parametrize("scheme", ["Api-Key", "Bearer", "bearer"])
def test_right_token_is_accepted(server, scheme, meta):
    ws = raw_session(server.url, {"Authorization": f"{scheme} {TOKEN}"})
    ws.send(demo_frame(meta, 5))
    assert unpackb(ws.recv())["ok"]
    ws.close()


@pytest.mark.filterwarnings("ignore:connect\\(\\) must be used:DeprecationWarning")
def test_openpi_client_with_api_key(server):
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    policy = WebsocketClientPolicy(server.url, api_key=TOKEN)
    assert policy.get_server_metadata()["protocol"] == "contextflow/1"
    policy._ws.close()


def test_health_and_metrics_need_no_token(server):
    assert server.get("/healthz") == (200, "ok\n")
    assert server.get("/metrics")[0] == 200
    assert server.metric('contextflow_errors_total{code="unauthorized"}') >= 5


# ------------------------------------------------------------------ max sessions


@pytest.fixture(scope="module")
def small_server(tiny_ckpt, episode_file):
    srv = ServerProcess(["--ckpt", str(tiny_ckpt), "--max-sessions", "2", "--default-demo", str(episode_file)])
    yield srv
    srv.stop()


def test_max_sessions_refuses_with_a_reason_then_admits(small_server, meta):
    a, b = raw_session(small_server.url), raw_session(small_server.url)
    with pytest.raises(InvalidStatus) as info:
        connect(small_server.url)
    assert info.value.response.status_code == 503 and b"max-sessions" in info.value.response.body
    with pytest.raises(OverloadedError):
        ContextFlowClient(small_server.url, backoff=NO_RETRY)
    a.send(packb(make_obs(meta, 0)))  # the admitted ones are served meanwhile
    assert unpackb(a.recv())["actions"].shape == (50, 7)
    a.close()
    assert wait_until(lambda: small_server.metric("contextflow_sessions") == 1)
    with ContextFlowClient(small_server.url, backoff=NO_RETRY) as c:
        assert c.infer(make_obs(meta, 0)).shape == (50, 7)  # default demo
    b.close()


def test_client_waits_for_a_free_slot_with_backoff(small_server, meta):
    import threading

    a, b = raw_session(small_server.url), raw_session(small_server.url)
    threading.Timer(0.3, a.close).start()  # a slot frees up while the client backs off
    with ContextFlowClient(small_server.url, backoff=Backoff(attempts=8, first_s=0.1, max_s=0.5)) as c:
        assert c.infer(make_obs(meta, 0)).shape == (50, 7)
    b.close()


# ------------------------------------------------------------------ request timeout


@pytest.fixture(scope="module", params=["5000", "0"], ids=["inline", "worker"])
def impatient_server(tiny_ckpt, episode_file, request):
    # Both paths a model call takes: on the loop thread (no await for the timer to fire at) and on the worker.
    srv = ServerProcess(["--ckpt", str(tiny_ckpt), "--default-demo", str(episode_file), "--request-timeout", "0.001",
                         "--inline-max-ms", request.param])
    yield srv
    srv.stop()


def test_request_timeout_is_an_error_not_a_hang(impatient_server, meta):
    with ContextFlowClient(impatient_server.url) as c:
        sent, after_a_call = 0, 0
        while sent < 2 or (after_a_call < 2 and sent < 20):  # the session survives its timeouts
            # A request that reached the model before its deadline still runs. Once one has, the batcher is idle
            # and (inline) runs the next on the loop thread, where no await is left for the timer to fire at.
            # (On a machine where decoding alone takes 1 ms, no request reaches the model.)
            time.sleep(0.2)
            after_a_call += impatient_server.metric("contextflow_model_calls_total") > 0
            with pytest.raises(ServerTimeoutError) as info:
                c.infer(make_obs(meta, 0))
            assert info.value.code == "timeout"
            sent += 1
    assert impatient_server.metric('contextflow_errors_total{code="timeout"}') == sent
    assert impatient_server.get("/healthz")[0] == 200
