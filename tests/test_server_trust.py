"""Retargeting a robot can trust (server/retargeting.py, sampling.json's localize_* and on_* settings): every
estimate carries a confidence and a status in the reply (both transports), the log and /metrics; an object that
left the scene is `not_found` and the configured action is taken (the demo replayed, or the episode's chunks
refused with `retarget_unsure`); a demo without a calibration is said to be unmoved, or refused where required."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import ServerProcess
from test_model_localize import camera, scene
from test_server_retarget import BLUE, DEST, MOVE, SIDE, demo, observation

from contextflow.client import ContextFlowClient, RetargetUnsureError
from contextflow.client.errors import InvalidRequestError
from contextflow.protocol import parse_episode, parse_observation


def serve(tmp_path_factory, name: str, **sampling) -> tuple[ServerProcess, object]:
    """A tiny demo_track model served as the prior alone (correction_scale 0) with retargeting and `sampling`."""
    from contextflow.model import build_policy, save_checkpoint
    from contextflow.model.config import get_config
    from contextflow.robots.libero import LAYOUT as LIBERO

    policy = build_policy(get_config("tiny", action_prior="demo_track", robot=LIBERO), seed=5)
    policy.set_sampling(policy.sampling.replace(correction_scale=0.0, retarget="localize", **sampling))
    path = tmp_path_factory.mktemp("ckpt") / name
    save_checkpoint(policy, path)
    return ServerProcess(["--ckpt", str(path), "--grpc-port", "0"]), policy


@pytest.fixture(scope="module")
def replaying(tmp_path_factory):
    pytest.importorskip("grpc")
    srv, policy = serve(tmp_path_factory, "replay")
    yield srv, policy
    srv.stop()


@pytest.fixture(scope="module")
def refusing(tmp_path_factory):
    srv, policy = serve(tmp_path_factory, "refuse", on_not_found="refuse", on_uncertain="refuse",
                        retarget_required=True)
    yield srv, policy
    srv.stop()


def gone() -> dict:
    """The demo's scene with its red object taken away: only the blue destination is left."""
    cam = camera(SIDE)
    return {"images": {"image": scene(cam, [(DEST, BLUE)]), "wrist_image": np.zeros((SIDE, SIDE, 3), np.uint8)},
            "state": observation(MOVE)["state"]}


def grpc_url(srv: ServerProcess) -> str:
    import re

    from conftest import wait_until

    assert wait_until(lambda: "grpc listening on" in srv.log(), timeout=30), srv.log()
    return "grpc://" + re.search(r"grpc listening on ([\d.]+:\d+)", srv.log()).group(1)


@pytest.mark.parametrize("transport", ["websocket", "grpc"])
def test_a_moved_object_is_found_with_its_confidence_on_both_transports(replaying, transport):
    srv, _ = replaying
    with ContextFlowClient(srv.url if transport == "websocket" else grpc_url(srv)) as client:
        sampling = client.metadata["sampling"]
        assert (sampling["on_not_found"], sampling["on_uncertain"], sampling["retarget_required"]) == \
               ("replay", "use", False)
        assert "warnings" not in client.set_demo(demo())
        client.infer({**observation(MOVE), "episode_start": True})
        found = client.last_reply["retarget"]
        assert found["status"] == "found" and found["action"] == "retargeted"
        obj = found["confidence"]["object"]
        assert obj["score"] >= sampling["localize_sure_score"] and obj["margin"] >= sampling["localize_sure_margin"]
        assert abs(obj["moved_m"] - np.linalg.norm(MOVE[:2])) < 0.02
        assert np.linalg.norm(np.array(found["object_m"])[:2] - MOVE[:2]) < 0.02


def test_an_object_that_left_the_scene_is_not_found_and_the_demo_replayed(replaying):
    srv, policy = replaying
    before = srv.metric('contextflow_retarget_total{status="not_found"}')
    with ContextFlowClient(srv.url) as client:
        client.set_demo(demo())
        actions = client.infer({**gone(), "episode_start": True})
        found = client.last_reply["retarget"]
        assert found["status"] == "not_found" and found["action"] == "replayed"
        assert found["confidence"]["object"]["score"] < client.metadata["sampling"]["localize_min_score"]
        # replayed: exactly the answer on the demo's own (unmoved) path
        meta = client.meta
        wire = parse_episode(demo().to_wire(), meta)
        want = policy.sample_actions([parse_observation(gone(), meta).to_model(wire.prompt)],
                                     [policy.encode_demo(wire.to_wire())])[0]
        np.testing.assert_allclose(actions, want, atol=1e-5)
    assert srv.metric('contextflow_retarget_total{status="not_found"}') == before + 1
    assert "retarget: not_found (replayed)" in srv.log()


def test_a_refusing_server_answers_the_whole_episode_with_retarget_unsure_until_the_next_one(refusing):
    srv, _ = refusing
    with ContextFlowClient(srv.url) as client:
        client.set_demo(demo())
        for first in (True, False):
            with pytest.raises(RetargetUnsureError) as refused:
                client.infer({**gone(), "episode_start": first})
            assert refused.value.code == "retarget_unsure" and refused.value.field == "retarget"
            assert "not found of where the demo's object is" in refused.value.message
        client.infer({**observation(MOVE), "episode_start": True})  # the object back in view: a new episode
        assert client.last_reply["retarget"]["status"] == "found"
    assert srv.metric('contextflow_errors_total{code="retarget_unsure"}') == 2
    assert srv.metric('contextflow_errors_total{code="internal"}') == 0


def test_a_demo_without_calibration_is_said_to_be_replayed(replaying):
    srv, _ = replaying
    before = srv.metric("contextflow_retarget_uncalibrated_demos_total")
    with ContextFlowClient(srv.url) as client:
        reply = client.set_demo(demo(calibrated=False))
        assert reply["warnings"] == ["demo.calibration: expected a calibration of one of the cameras ['image', "
                                     "'wrist_image']: this checkpoint retargets the demo to where its object is "
                                     "(docs/PROTOCOL.md §5.2); without one the demo is replayed where it was, not "
                                     "retargeted"]
        client.infer({**observation(MOVE), "episode_start": True})
        assert "retarget" not in client.last_reply
    assert srv.metric("contextflow_retarget_uncalibrated_demos_total") == before + 1
    assert "set_demo: demo.calibration: expected a calibration" in srv.log()


def test_a_demo_without_calibration_is_refused_where_one_is_required(refusing):
    srv, _ = refusing
    with ContextFlowClient(srv.url) as client:
        with pytest.raises(InvalidRequestError) as refused:
            client.set_demo(demo(calibrated=False))
        assert refused.value.code == "missing_field" and refused.value.field == "demo.calibration"
        assert "retarget_required" in refused.value.message
        client.set_demo(demo())  # the session goes on
        client.infer({**observation(MOVE), "episode_start": True})
        assert client.last_reply["retarget"]["status"] == "found"
