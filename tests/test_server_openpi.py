"""Unmodified openpi clients: metadata on connect, plain observation dicts (LIBERO and ALOHA layouts), demo from
--default-demo, errors as text frames that openpi's client raises."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import ServerProcess, expected_actions, make_obs
from openpi_client import msgpack_numpy
from openpi_client.websocket_client_policy import WebsocketClientPolicy
from websockets.sync.client import connect

from contextflow.protocol import Episode

TOL = 1e-5
# openpi-client 0.1.2 calls websockets' connect() the pre-17 way; that warning is theirs.
pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used:DeprecationWarning")


@pytest.fixture
def openpi_policy(server):
    """The real openpi client, closed after the test."""
    opened = []

    def make(**kwargs) -> WebsocketClientPolicy:
        opened.append(WebsocketClientPolicy(server.url, **kwargs))
        return opened[-1]

    yield make
    for p in opened:
        p._ws.close()


@pytest.fixture(scope="module")
def server(tiny_ckpt, episode_file):
    srv = ServerProcess(["--ckpt", str(tiny_ckpt), "--default-demo", str(episode_file)])
    yield srv
    srv.stop()


def libero_obs(seed: int, side: int = 224) -> dict:
    """openpi's LIBERO example layout: 224x224 images, 8-d state, prompt."""
    rng = np.random.default_rng(seed)
    return {
        "observation/image": rng.integers(0, 256, (side, side, 3), dtype=np.uint8),
        "observation/wrist_image": rng.integers(0, 256, (side, side, 3), dtype=np.uint8),
        "observation/state": rng.normal(size=8).astype(np.float32),
        "prompt": "task number 99",
    }


def as_ours(obs: dict, meta) -> dict:
    first, second = meta.cameras
    return {"images": {first: obs["observation/image"], second: obs["observation/wrist_image"]},
            "state": obs["observation/state"], "prompt": obs["prompt"]}


def test_raw_openpi_frames_in_libero_layout(server, meta, tiny_policy, episode_file):
    obs = libero_obs(0)
    with connect(server.url, compression=None, max_size=None) as ws:
        metadata = msgpack_numpy.unpackb(ws.recv())  # openpi's client reads this first, then ignores it
        assert metadata["protocol"] == "contextflow/1"
        ws.send(msgpack_numpy.packb({**obs, "seed": 11}))
        reply = msgpack_numpy.unpackb(ws.recv())
    assert reply["actions"].shape == (50, 7) and reply["actions"].dtype == np.float32
    assert "infer_ms" in reply["server_timing"]
    want = expected_actions(tiny_policy, meta, Episode.load(episode_file), as_ours(obs, meta), 11)
    np.testing.assert_allclose(reply["actions"], want, atol=TOL)


def test_real_openpi_client_policy(server, openpi_policy, meta, tiny_policy, episode_file):
    policy = openpi_policy()
    assert policy.get_server_metadata()["preset"] == "tiny"
    for i in range(3):
        obs = libero_obs(i)
        result = policy.infer({**obs, "seed": i})
        want = expected_actions(tiny_policy, meta, Episode.load(episode_file), as_ours(obs, meta), i)
        np.testing.assert_allclose(result["actions"], want, atol=TOL)
    policy.reset()


def test_real_openpi_client_with_api_key_header_on_an_open_server(server, openpi_policy):
    policy = openpi_policy(api_key="anything")  # an open server ignores the header
    assert policy.infer(libero_obs(5))["actions"].shape == (50, 7)


def test_openpi_client_sees_errors_and_keeps_its_session(server, openpi_policy):
    policy = openpi_policy()
    bad = libero_obs(0)
    bad["observation/state"] = np.full(8, np.nan, np.float32)
    with pytest.raises(RuntimeError) as info:
        policy.infer(bad)
    error = json.loads(str(info.value).split("\n", 1)[1])["error"]
    assert error["code"] == "invalid_field" and error["field"] == "observation/state"
    assert policy.infer(libero_obs(1))["actions"].shape == (50, 7)  # same connection, still served


def test_aloha_layout_channels_first(server, openpi_policy, meta, tiny_policy, episode_file):
    rng = np.random.default_rng(3)
    h, w = meta.image_size
    images = {cam: rng.integers(0, 256, (3, h, w), dtype=np.uint8) for cam in meta.cameras}
    obs = {"images": images, "state": rng.normal(size=8).astype(np.float32)}
    policy = openpi_policy()
    got = policy.infer({**obs, "seed": 2})["actions"]
    ours = {"images": {c: np.moveaxis(i, 0, -1) for c, i in images.items()}, "state": obs["state"]}
    want = expected_actions(tiny_policy, meta, Episode.load(episode_file), ours, 2)
    np.testing.assert_allclose(got, want, atol=TOL)


def test_default_demo_survives_reset(server, openpi_policy, meta, tiny_policy, episode_file):
    """A session that set its own demo and then resets answers as the default demo does, at the same seed."""
    from conftest import make_episode

    from contextflow.protocol import parse_episode

    policy = openpi_policy()
    ws = policy._ws  # openpi's reset() sends nothing; ours does: the default demo must come back
    own = make_episode(meta, seed=7)
    ws.send(msgpack_numpy.packb({"op": "set_demo", "demo": parse_episode(own.to_wire(), meta).to_wire()}))
    assert msgpack_numpy.unpackb(ws.recv())["ok"]
    obs = libero_obs(2)
    with_own = policy.infer({**obs, "seed": 4})["actions"]
    np.testing.assert_allclose(with_own, expected_actions(tiny_policy, meta, own, as_ours(obs, meta), 4), atol=TOL)
    ws.send(msgpack_numpy.packb({"op": "reset"}))
    assert msgpack_numpy.unpackb(ws.recv())["ok"]
    default = expected_actions(tiny_policy, meta, Episode.load(episode_file), as_ours(obs, meta), 4)
    assert np.abs(with_own - default).max() > 1e-2  # the two demos answer apart, so the next line can fail
    np.testing.assert_allclose(policy.infer({**obs, "seed": 4})["actions"], default, atol=TOL)


def test_our_layout_from_the_openpi_client(server, openpi_policy, meta):
    policy = openpi_policy()
    assert policy.infer(make_obs(meta, 0))["actions"].shape == (50, 7)


def test_demo_carried_in_every_observation(server, openpi_policy, meta, tiny_policy):
    from conftest import make_episode

    from contextflow.protocol import parse_episode

    ep = make_episode(meta, seed=42)
    demo = parse_episode(ep.to_wire(), meta).to_wire()  # an openpi user subsamples once, then sends it along
    policy = openpi_policy()
    encoded_before = server.metric('contextflow_model_latency_seconds_count{kind="encode_demo"}')
    for i in range(3):
        obs = libero_obs(i)
        got = policy.infer({**obs, "demo": demo, "seed": i})["actions"]
        np.testing.assert_allclose(got, expected_actions(tiny_policy, meta, ep, as_ours(obs, meta), i), atol=TOL)
    assert server.metric('contextflow_model_latency_seconds_count{kind="encode_demo"}') == encoded_before + 1
