"""The Python gRPC client's own paths against a real server, on grpcio's public API only: its receive deadline on
the caller's thread's stream (a shared watcher cancels the call at the deadline, and the server sees the stream
end), the reconnect after it, both through a channel that has nothing but `grpc.Channel`'s interface; no grpcio
internals in its source; and the written-out InferReply decode equal to the generic one."""

from __future__ import annotations

import ast
import inspect
import threading
import time

import numpy as np
import pytest
from conftest import make_episode, make_obs, wait_until

grpc = pytest.importorskip("grpc")

from contextflow.client import ContextFlowClient, ReceiveTimeoutError  # noqa: E402
from contextflow.client import grpc_transport  # noqa: E402
from contextflow.protocol import contextflow_pb2 as pb  # noqa: E402
from contextflow.protocol.grpc_wire import _infer_map, _to_map, to_tensor  # noqa: E402
from test_grpc import BothPorts  # noqa: E402


class PublicChannel(grpc.Channel):
    """grpc.Channel's public interface and nothing else, around a real channel: a client that reaches past it (the
    cython channel, segregated calls) fails with AttributeError. Records the multi-callables asked for."""

    def __init__(self, channel: grpc.Channel) -> None:
        self.__inner = channel  # name-mangled: not an attribute anyone could take for grpc's own
        self.asked: list[tuple[str, str]] = []

    def _multi(self, kind: str, method: str, request_serializer=None, response_deserializer=None,
               _registered_method=False):
        self.asked.append((kind, method))
        return getattr(self.__inner, kind)(method, request_serializer, response_deserializer, _registered_method)

    def unary_unary(self, *args, **kwargs):
        return self._multi("unary_unary", *args, **kwargs)

    def unary_stream(self, *args, **kwargs):
        return self._multi("unary_stream", *args, **kwargs)

    def stream_unary(self, *args, **kwargs):
        return self._multi("stream_unary", *args, **kwargs)

    def stream_stream(self, *args, **kwargs):
        return self._multi("stream_stream", *args, **kwargs)

    def subscribe(self, callback, try_to_connect=False):
        self.__inner.subscribe(callback, try_to_connect)

    def unsubscribe(self, callback):
        self.__inner.unsubscribe(callback)

    def close(self):
        self.__inner.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


@pytest.fixture
def public_channels(monkeypatch) -> list[PublicChannel]:
    """Every channel the client opens is a PublicChannel."""
    made: list[PublicChannel] = []
    real = grpc.insecure_channel

    def insecure_channel(target, options=None, compression=None):
        made.append(PublicChannel(real(target, options, compression)))
        return made[-1]

    monkeypatch.setattr(grpc, "insecure_channel", insecure_channel)
    return made


def test_the_client_names_no_grpcio_internals():
    """Nothing private of grpc's is imported or reached: `grpc._channel`, `grpc._cython.cygrpc`, `x._channel`."""
    tree = ast.parse(inspect.getsource(grpc_transport))
    private = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "grpc":
            private += [f"from {node.module} import {a.name}" for a in node.names
                        if "._" in f".{node.module}" or a.name.startswith("_")]
        elif isinstance(node, ast.Import):
            private += [f"import {a.name}" for a in node.names if a.name.startswith("grpc.") and "._" in a.name]
        elif isinstance(node, ast.Attribute) and node.attr.startswith("_") and not node.attr.startswith("__"):
            base = node.value
            if isinstance(base, ast.Name) and base.id in ("grpc", "cygrpc", "channel", "_channel"):
                private.append(f"{base.id}.{node.attr}")
            elif isinstance(base, ast.Name) and base.id == "self":
                continue
        elif isinstance(node, ast.Name) and node.id == "cygrpc":
            private.append("cygrpc")
    assert private == [], sorted(set(private))


def test_a_reply_later_than_the_timeout_raises_and_the_client_reconnects(tiny_ckpt, meta, public_channels):
    srv = BothPorts(["--ckpt", str(tiny_ckpt), "--flow-steps", "1000", "--no-warmup"])  # an infer takes seconds
    try:
        with ContextFlowClient(srv.grpc_url, timeout=0.3) as client:
            client.set_demo(make_episode(meta, seed=1))
            assert srv.metric('contextflow_transport_sessions{transport="grpc"}') == 1
            started = time.monotonic()
            with pytest.raises(ReceiveTimeoutError):
                client.infer(make_obs(meta, 0), seed=1)
            assert time.monotonic() - started < 5  # the deadline, not the reply (seconds away)
            # the late recv's stream was cancelled: the server's session ends (no stream left open behind it)
            assert wait_until(lambda: srv.metric('contextflow_transport_sessions{transport="grpc"}') == 0,
                              timeout=60), srv.log()[-2000:]
            client.timeout = 120.0
            actions = client.infer(make_obs(meta, 0), seed=1)  # a new stream, the demo re-sent
        assert actions.shape == (meta.action_horizon, meta.action_dim)
        assert len(public_channels) == 2  # the first stream's channel, then the reconnect's
        assert all(ch.asked == [("stream_stream", "/contextflow.v1.ContextFlow/Session")] for ch in public_channels)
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
