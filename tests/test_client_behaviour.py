"""Client behaviour against a real server: typed errors, receive timeout, async twin, local subsampling."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest
from conftest import ServerProcess, expected_actions, make_episode, make_obs

from contextflow.client import (
    AsyncContextFlowClient,
    Backoff,
    ContextFlowClient,
    DemoEvictedError,
    InvalidRequestError,
    NoDemoError,
    ReceiveTimeoutError,
    ServerError,
)
from contextflow.client.errors import error_for, server_error
from contextflow.protocol import Episode, ValidationError, error_text

@pytest.fixture(scope="module")
def server(tiny_ckpt, episode_file):
    srv = ServerProcess(["--ckpt", str(tiny_ckpt), "--default-demo", str(episode_file)])
    yield srv
    srv.stop()


@pytest.mark.parametrize("code,cls", [("no_demo", NoDemoError), ("demo_evicted", DemoEvictedError),
                                      ("unknown_camera", InvalidRequestError), ("whatever_new", ServerError)])
def test_error_frames_become_typed_exceptions(code, cls):
    err = server_error(error_text(ValidationError("m", field="f", code=code)))
    assert type(err) is cls and (err.code, err.message, err.field) == (code, "m", "f")
    assert isinstance(error_for(code, "m"), ServerError)


def test_invalid_request_raises_and_the_client_goes_on(server, meta):
    with ContextFlowClient(server.url) as client:
        obs = make_obs(meta, 0)
        obs["images"] = {**obs["images"], "periscope": obs["images"][meta.cameras[0]]}
        with pytest.raises(InvalidRequestError) as info:
            client.infer(obs)
        assert info.value.code == "unknown_camera" and info.value.field == "images.periscope"
        assert client.infer(make_obs(meta, 0)).shape == (50, 7)


def test_receive_timeout_drops_the_connection_and_recovers(server, meta):
    client = ContextFlowClient(server.url, timeout=0.001)  # no model call answers within 1 ms
    with pytest.raises(ReceiveTimeoutError):
        client.infer(make_obs(meta, 0))
    client.timeout = 30
    assert client.infer(make_obs(meta, 0)).shape == (50, 7)  # a fresh connection: no stale reply mixes in
    client.close()


def test_set_demo_subsamples_locally(server, meta):
    long_demo = make_episode(meta, seed=1, steps=800, image_side=96)
    with ContextFlowClient(server.url) as client:
        reply = client.set_demo(long_demo)
        spec = meta.demo_spec
        frame_bytes = len(client._demo)
    raw_bytes = sum(v.nbytes for v in long_demo.images.values())
    assert frame_bytes < 0.05 * raw_bytes  # 8 frames per camera at the model's size travel, not 800 at 96x96
    assert frame_bytes < len(meta.cameras) * spec.frames * 32 * 32 * 3 + 64 * 1024
    assert reply["ok"]


def test_reset_returns_to_the_default_demo(server, meta, tiny_policy, episode_file):
    """After reset the session answers as the default demo (--default-demo) does, at the same seed: what the
    in-process model answers for that demo, and what a fresh session that never set a demo answers."""
    obs = make_obs(meta, 0)
    default_demo = expected_actions(tiny_policy, meta, Episode.load(episode_file), obs, 1)
    with ContextFlowClient(server.url) as client:
        client.set_demo(make_episode(meta, seed=2))
        own = client.infer(obs, seed=1)
        client.reset()
        after = client.infer(obs, seed=1)
    with ContextFlowClient(server.url) as fresh:
        never_set = fresh.infer(obs, seed=1)
    np.testing.assert_allclose(own, expected_actions(tiny_policy, meta, make_episode(meta, seed=2), obs, 1),
                               atol=1e-5)
    assert np.abs(own - default_demo).max() > 1e-2  # the two demos answer apart, so the next lines can fail
    np.testing.assert_allclose(after, default_demo, atol=1e-5)
    np.testing.assert_allclose(after, never_set, atol=1e-5)


def test_async_client_errors_and_reconnect(server, meta):
    async def go() -> None:
        async with AsyncContextFlowClient(server.url, backoff=Backoff(attempts=3, first_s=0.01)) as client:
            assert client.metadata["protocol"] == "contextflow/1"
            await client.set_demo(make_episode(meta, seed=3))
            first = await client.infer(make_obs(meta, 0), seed=2)
            with pytest.raises(InvalidRequestError):
                await client.infer({**make_obs(meta, 0), "state": np.zeros(2, np.float32)})
            await client._ws.close()  # the link drops: the next call reconnects and re-sends the demo
            again = await client.infer(make_obs(meta, 0), seed=2)
            np.testing.assert_allclose(again, first, atol=1e-5)
            await client.reset()

    asyncio.run(go())


def test_observation_may_not_carry_the_op_key(server, meta):
    with ContextFlowClient(server.url) as client:
        with pytest.raises(ValueError):
            client.infer({**make_obs(meta, 0), "op": "reset"})


def test_client_sends_openpi_layouts_in_ours_and_refuses_bad_ones_locally(server, meta):
    rng = np.random.default_rng(0)
    first, second = meta.cameras
    libero = {"observation/image": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
              "observation/wrist_image": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
              "observation/state": rng.normal(size=8).astype(np.float32)}
    ours = {"images": {first: libero["observation/image"], second: libero["observation/wrist_image"]},
            "state": libero["observation/state"]}
    errors_before = server.metric("contextflow_errors_total")
    with ContextFlowClient(server.url) as client:
        np.testing.assert_allclose(client.infer(libero, seed=3), client.infer(ours, seed=3), atol=1e-6)
        with pytest.raises(InvalidRequestError) as info:
            client.infer({**ours, "state": np.full(8, np.nan, np.float32)})
        assert info.value.field == "state"
    assert server.metric("contextflow_errors_total") == errors_before  # refused here, never sent
