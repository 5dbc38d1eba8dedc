"""The Python gRPC client's own paths against a real server: its receive deadline on grpc's sync stream (the
caller's thread waits, a shared watcher cancels at the deadline), the reconnect after it, and the written-out
InferReply decode equal to the generic one."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import make_episode, make_obs

grpc = pytest.importorskip("grpc")

from contextflow.client import ContextFlowClient, ReceiveTimeoutError  # noqa: E402
from contextflow.protocol import contextflow_pb2 as pb  # noqa: E402
from contextflow.protocol.grpc_wire import _infer_map, _to_map, to_tensor  # noqa: E402
from test_grpc import BothPorts  # noqa: E402


def test_a_reply_later_than_the_timeout_raises_and_the_client_reconnects(tiny_ckpt, meta):
    srv = BothPorts(["--ckpt", str(tiny_ckpt), "--flow-steps", "1000", "--no-warmup"])  # an infer takes seconds
    try:
        with ContextFlowClient(srv.grpc_url, timeout=0.3) as client:
            client.set_demo(make_episode(meta, seed=1))
            with pytest.raises(ReceiveTimeoutError):
                client.infer(make_obs(meta, 0), seed=1)
            client.timeout = 120.0
            actions = client.infer(make_obs(meta, 0), seed=1)  # a new stream, the demo re-sent
        assert actions.shape == (meta.action_horizon, meta.action_dim)
    finally:
        srv.stop()


def test_the_written_out_infer_decode_equals_the_generic_one():
    reply = pb.InferReply(actions=to_tensor(np.arange(6, dtype=np.float32).reshape(2, 3)),
                          server_timing=pb.ServerTiming(infer_ms=1.5, queue_ms=0.5, batch_size=3, parse_ms=0.25,
                                                        total_ms=2.5),
                          retarget=pb.Retarget(object_m=[0.1, 0, 0], destination_m=[0, 0.2, 0]))
    fast, generic = _infer_map(reply), _to_map(reply)
    assert fast.keys() == generic.keys() and fast["server_timing"] == generic["server_timing"]
    assert fast["retarget"] == generic["retarget"]
    np.testing.assert_array_equal(fast["actions"], generic["actions"])
    reply.ClearField("retarget")
    assert "retarget" not in _infer_map(reply) and "retarget" not in _to_map(reply)
    assert set(pb.InferReply.DESCRIPTOR.fields_by_name) == {"actions", "server_timing", "retarget"}
    assert set(pb.ServerTiming.DESCRIPTOR.fields_by_name) == set(fast["server_timing"])  # a new field: add it
