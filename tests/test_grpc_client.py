"""The Python gRPC client's own paths against a real server: its receive deadline on the caller's thread's stream
(a shared watcher cancels at the deadline), the reconnect after it, on grpc's single-threaded call and on the
public API's request iterator (used where the grpcio installed lacks the internals); and the written-out
InferReply decode equal to the generic one."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from conftest import make_episode, make_obs

grpc = pytest.importorskip("grpc")

from contextflow.client import ContextFlowClient, ReceiveTimeoutError  # noqa: E402
from contextflow.client import grpc_transport  # noqa: E402
from contextflow.protocol import contextflow_pb2 as pb  # noqa: E402
from contextflow.protocol.grpc_wire import _infer_map, _to_map, to_tensor  # noqa: E402
from test_grpc import BothPorts  # noqa: E402


def test_the_installed_grpcio_has_what_the_single_threaded_stream_needs():
    assert grpc_transport._SINGLE_THREADED  # else every grpc:// client is on the slower iterator stream


@pytest.mark.parametrize("single_threaded", [True, False], ids=["single_threaded", "iterator"])
def test_a_reply_later_than_the_timeout_raises_and_the_client_reconnects(tiny_ckpt, meta, single_threaded,
                                                                         monkeypatch):
    monkeypatch.setattr(grpc_transport, "_SINGLE_THREADED", single_threaded)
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


def test_the_deadline_watcher_cancels_only_a_recv_past_its_deadline():
    class Conn:  # what _Deadlines uses of a GrpcConnection
        def __init__(self) -> None:
            self.deadline, self.timed_out, self.cancelled, self._call = None, False, threading.Event(), self

        def cancel(self) -> None:
            self.cancelled.set()

    late, waiting, answered = Conn(), Conn(), Conn()
    now = time.monotonic()
    grpc_transport._Deadlines.watch(waiting, now + 30)
    grpc_transport._Deadlines.watch(answered, now + 0.05)
    answered.deadline = None  # its reply came in time
    grpc_transport._Deadlines.watch(late, now + 0.2)
    assert late.cancelled.wait(5) and late.timed_out
    assert not waiting.cancelled.is_set() and not answered.cancelled.is_set()
    waiting.deadline = None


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
