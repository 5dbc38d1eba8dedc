"""Round trips against a real server process: answers equal the in-process model's, batched or not."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest
from conftest import ServerProcess, expected_actions, infer_together, make_episode, make_obs
from websockets.sync.client import connect

from contextflow.client import AsyncContextFlowClient, ChunkExecutor, ContextFlowClient, NoDemoError
from contextflow.protocol import make_set_demo, packb, unpackb

TOL = 1e-5


@pytest.fixture(scope="module")
def server(tiny_ckpt):
    srv = ServerProcess(["--ckpt", str(tiny_ckpt), "--batch-window-ms", "20"])
    yield srv
    srv.stop()


def test_metadata_frame_has_pinned_keys(server, meta):
    with ContextFlowClient(server.url) as client:
        md = client.metadata
    assert md["protocol"] == "contextflow/1"
    assert md["preset"] == "tiny" and md["cameras"] == list(meta.cameras)
    assert md["image_size"] == list(meta.image_size)
    assert (md["state_dim"], md["action_dim"], md["action_horizon"], md["flow_steps"]) == (8, 7, 50, 10)
    assert md["demo_spec"] == {"frames": 8, "states": 128, "actions": 128}
    assert {"max_frame_bytes", "max_sessions", "cache_bytes", "request_timeout_s"} <= set(md["limits"])


def test_set_demo_infer_round_trip(server, meta):
    with ContextFlowClient(server.url) as client:
        reply = client.set_demo(make_episode(meta, seed=1, steps=300))  # subsampled here, before sending
        assert reply["ok"] and len(reply["demo_id"]) == 64
        actions = client.infer(make_obs(meta, 0))
        assert actions.shape == (50, 7) and actions.dtype == np.float32 and np.isfinite(actions).all()
        assert client.server_timing["infer_ms"] > 0


def test_two_sessions_get_the_in_process_answer_for_their_own_demo(server, meta, tiny_policy):
    ep_a, ep_b = make_episode(meta, seed=2), make_episode(meta, seed=3, steps=200)
    obs = make_obs(meta, 1)
    with ContextFlowClient(server.url) as a, ContextFlowClient(server.url) as b:
        a.set_demo(ep_a)
        b.set_demo(ep_b)
        got_a, got_b = a.infer(obs, seed=7), b.infer(obs, seed=7)
    np.testing.assert_allclose(got_a, expected_actions(tiny_policy, meta, ep_a, obs, 7), atol=TOL)
    np.testing.assert_allclose(got_b, expected_actions(tiny_policy, meta, ep_b, obs, 7), atol=TOL)
    assert np.abs(got_a - got_b).max() > 1e-3  # the demo matters


def test_batched_answers_equal_unbatched(server, meta):
    n = 6
    episodes = [make_episode(meta, seed=10 + i) for i in range(n)]
    clients = [ContextFlowClient(server.url) for _ in range(n)]
    try:
        for c, ep in zip(clients, episodes):
            c.set_demo(ep)
        alone = [c.infer(make_obs(meta, i), seed=i) for i, c in enumerate(clients)]  # one at a time
        batches_before = server.metric("contextflow_batch_size_count")
        together, sizes = infer_together(clients, [{"obs": make_obs(meta, i), "seed": i} for i in range(n)])
        assert max(sizes) > 1, f"requests were never batched: {sizes}"
        assert server.metric("contextflow_batch_size_count") - batches_before < n
        for i in range(n):
            np.testing.assert_allclose(together[i], alone[i], atol=TOL)
    finally:
        for c in clients:
            c.close()


def test_identical_demo_reuses_the_cache(server, meta):
    ep = make_episode(meta, seed=20)
    with ContextFlowClient(server.url) as a, ContextFlowClient(server.url) as b:
        first, second = a.set_demo(ep), b.set_demo(ep)
    assert first["demo_id"] == second["demo_id"]
    assert second["cached"] and second["encode_ms"] == 0.0


def test_infer_before_demo_is_no_demo(server, meta):
    with ContextFlowClient(server.url) as client:
        with pytest.raises(NoDemoError) as info:
            client.infer(make_obs(meta, 0))
        assert info.value.code == "no_demo" and info.value.field == "demo"


def test_reset_forgets_the_demo(server, meta):
    with ContextFlowClient(server.url) as client:
        client.set_demo(make_episode(meta, seed=4))
        client.infer(make_obs(meta, 0))
        client.reset()
        with pytest.raises(NoDemoError):
            client.infer(make_obs(meta, 0))


def test_demo_id_in_the_observation_selects_a_held_demo(server, meta, tiny_policy):
    ep, obs = make_episode(meta, seed=5), make_obs(meta, 2)
    with ContextFlowClient(server.url) as owner, connect(server.url) as raw:
        demo_id = owner.set_demo(ep)["demo_id"]
        raw.recv()  # metadata
        raw.send(packb({**obs, "demo_id": demo_id, "seed": 3}))
        reply = unpackb(raw.recv())
    np.testing.assert_allclose(reply["actions"], expected_actions(tiny_policy, meta, ep, obs, 3), atol=TOL)


def test_prompt_in_the_observation_overrides_the_demo_prompt(server, meta):
    with ContextFlowClient(server.url) as client:
        client.set_demo(make_episode(meta, seed=6))
        default = client.infer(make_obs(meta, 0), seed=1)
        same = client.infer(make_obs(meta, 0, prompt="task number 6"), seed=1)
        other = client.infer(make_obs(meta, 0, prompt="something else entirely"), seed=1)
    np.testing.assert_allclose(default, same, atol=TOL)
    assert np.abs(default - other).max() > 1e-4


def test_raw_frames_in_our_layout(server, meta, tiny_policy):
    ep, obs = make_episode(meta, seed=8), make_obs(meta, 3)
    with connect(server.url, compression=None) as ws:
        assert unpackb(ws.recv())["protocol"] == "contextflow/1"
        from contextflow.protocol import parse_episode

        ws.send(packb(make_set_demo(parse_episode(ep.to_wire(), meta))))
        assert unpackb(ws.recv())["ok"]
        ws.send(packb({"op": "infer", "obs": {**obs, "seed": 4}}))
        reply = unpackb(ws.recv())
    assert set(reply) >= {"actions", "server_timing"} and reply["actions"].dtype == np.float32
    np.testing.assert_allclose(reply["actions"], expected_actions(tiny_policy, meta, ep, obs, 4), atol=TOL)


def test_async_client_round_trip(server, meta, tiny_policy):
    ep, obs = make_episode(meta, seed=9), make_obs(meta, 4)

    async def go() -> list[np.ndarray]:
        async with AsyncContextFlowClient(server.url) as client:
            await client.set_demo(ep)
            return await asyncio.gather(*(client.infer(obs, seed=5) for _ in range(3)))  # serialized by its lock

    for got in asyncio.run(go()):
        np.testing.assert_allclose(got, expected_actions(tiny_policy, meta, ep, obs, 5), atol=TOL)


def test_async_client_made_outside_any_loop(server, meta, tiny_policy):
    # A robot script may build the client before asyncio.run(); its lock must belong to the loop that uses it
    # (before Python 3.10 an asyncio.Lock binds to the loop current at creation, and contention then fails).
    ep, obs = make_episode(meta, seed=9), make_obs(meta, 4)
    client = AsyncContextFlowClient(server.url)

    async def go() -> list[np.ndarray]:
        async with client:
            await client.set_demo(ep)
            return await asyncio.gather(*(client.infer(obs, seed=5) for _ in range(3)))

    for got in asyncio.run(go()):
        np.testing.assert_allclose(got, expected_actions(tiny_policy, meta, ep, obs, 5), atol=TOL)


def test_chunk_executor_drives_a_client(server, meta):
    with ContextFlowClient(server.url) as client:
        client.set_demo(make_episode(meta, seed=11))
        executor = ChunkExecutor(lambda o: client.infer(o, seed=0), replan_every=5)
        obs = make_obs(meta, 5)
        actions = [executor.step(obs) for _ in range(7)]
        chunk = client.infer(obs, seed=0)
    np.testing.assert_allclose(np.stack(actions[:5]), chunk[:5], atol=TOL)
    np.testing.assert_allclose(actions[5], chunk[0], atol=TOL)  # replanned at step 5
