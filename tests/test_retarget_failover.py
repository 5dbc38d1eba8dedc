"""An episode's retargeting estimate survives a reconnect and a failover (issue: "retargeting a robot can trust"):
the estimate is made once, at the episode's start, and a client whose replica is SIGKILLed mid-episode continues
the episode on another replica behind the real HAProxy with that same estimate (the reply says `carried`), never a
fresh localization of a scene in which the object may already be in the hand."""

from __future__ import annotations

import signal
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import ServerProcess, unavailable, wait_until
from test_server_retarget import MOVE, observation
from test_server_trust import serve

from contextflow.client import ContextFlowClient

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "deploy"))
from local_haproxy import Balancer, find_haproxy  # noqa: E402

LATER = np.array([-0.05, 0.07, 0.0])  # where the object "is" later in the episode: a fresh look would see this


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    if find_haproxy() is None:
        unavailable("haproxy is not installed (apt-get install -y haproxy; .ci/run does it): the failover test needs "
                    "the real one")
    first, policy = serve(tmp_path_factory, "failover")
    second = ServerProcess(first.args[:2])  # the same checkpoint, a second replica
    lb = Balancer([first.port, second.port])
    yield [first, second], lb, policy
    lb.stop()
    for r in (first, second):
        if r.proc.poll() is None:
            r.stop()


def test_a_killed_replicas_episode_continues_elsewhere_with_the_same_estimate(fleet):
    from test_server_retarget import demo

    replicas, lb, policy = fleet
    with ContextFlowClient(lb.url) as client:
        client.set_demo(demo())
        client.infer({**observation(MOVE), "episode_start": True})
        start = client.last_reply["retarget"]
        assert start["status"] == "found" and not start.get("carried")
        client.infer(observation(MOVE))  # mid-episode on the same replica: no new estimate
        assert "retarget" not in client.last_reply
        serving = [r for r in replicas if r.metric("contextflow_sessions") == 1]
        assert len(serving) == 1, [r.metric("contextflow_sessions") for r in replicas]
        serving[0].proc.send_signal(signal.SIGKILL)
        serving[0].proc.wait(10)
        actions = client.infer(observation(LATER))  # the same episode, the object elsewhere by now
        after = client.last_reply["retarget"]
        assert after["carried"] is True and after["status"] == start["status"] and after["action"] == "retargeted"
        np.testing.assert_allclose(after["object_m"], start["object_m"], atol=1e-9)
        np.testing.assert_allclose(after["destination_m"], start["destination_m"], atol=1e-9)
        other = next(r for r in replicas if r is not serving[0])
        assert wait_until(lambda: "continuing an episode with its estimate" in other.log(), timeout=5), other.log()
        # the answer is the path moved by the start's estimate, not by a look at this observation
        from contextflow.model.retarget import retargeted
        from contextflow.protocol import parse_episode, parse_observation
        from contextflow.robots.libero import LAYOUT as LIBERO

        meta = client.meta
        wire = parse_episode(demo().to_wire(), meta)
        cache = retargeted(policy.encode_demo(wire.to_wire()), np.array(start["object_m"]),
                           np.array(start["destination_m"]), policy.norm_stats, LIBERO)
        want = policy.sample_actions([parse_observation(observation(LATER), meta).to_model(wire.prompt)], [cache])[0]
        np.testing.assert_allclose(actions, want, atol=1e-5)
        # and a new episode on the surviving replica localizes afresh
        client.infer({**observation(LATER), "episode_start": True})
        fresh = client.last_reply["retarget"]
        assert not fresh.get("carried") and np.linalg.norm(np.array(fresh["object_m"])[:2] - LATER[:2]) < 0.02


def test_a_carried_estimate_is_validated_naming_the_field(fleet):
    from contextflow.client.errors import InvalidRequestError
    from test_server_retarget import demo

    replicas, lb, _ = fleet
    alive = next(r for r in replicas if r.proc.poll() is None)
    with ContextFlowClient(alive.url) as client:
        client.set_demo(demo())
        bad = {"object_m": [0.0, 5.0, 0.0], "destination_m": [0.0, 0.0, 0.0], "status": "found",
               "action": "retargeted"}
        with pytest.raises(InvalidRequestError) as refused:
            client.infer({**observation(MOVE), "retarget": bad})
        assert refused.value.field == "retarget.object_m" and "within 1" in refused.value.message
        with pytest.raises(InvalidRequestError) as refused:
            client.infer({**observation(MOVE), "retarget": {**bad, "object_m": [0, 0, 0], "status": "sure"}})
        assert refused.value.field == "retarget.status"
        with pytest.raises(InvalidRequestError) as refused:  # a turn estimate is radians within pi
            client.infer({**observation(MOVE), "retarget": {**bad, "object_m": [0, 0, 0], "object_yaw_rad": 4.0}})
        assert refused.value.field == "retarget.object_yaw_rad" and "within pi" in refused.value.message
