"""gRPC's standard services on the gRPC port, used as gRPC tools use them: grpc.health.v1.Health through the
standard stub (what grpc_health_probe and Kubernetes' gRPC probes call: Check, Watch, List), server reflection
through a reflection client that knows no .proto of ours (a method found by its name, as `grpcurl describe` asks;
grpcurl itself where it is installed), both health RPCs truthful through a drain, and bytes that are no request
refused INVALID_ARGUMENT by every service, the standard ones too."""

from __future__ import annotations

import shutil
import subprocess
import threading

import numpy as np
import pytest
from conftest import make_episode, make_obs, wait_until

grpc = pytest.importorskip("grpc")
health_pb2 = pytest.importorskip("grpc_health.v1.health_pb2")
from grpc_health.v1 import health_pb2_grpc  # noqa: E402
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc  # noqa: E402
from grpc_reflection.v1alpha.proto_reflection_descriptor_database import (  # noqa: E402
    ProtoReflectionDescriptorDatabase,
)
from google.protobuf import descriptor_pool, message_factory  # noqa: E402

from contextflow.client import ContextFlowClient  # noqa: E402
from test_grpc import BothPorts  # noqa: E402

SERVING, NOT_SERVING = health_pb2.HealthCheckResponse.SERVING, health_pb2.HealthCheckResponse.NOT_SERVING
SERVICE = "contextflow.v1.ContextFlow"


@pytest.fixture(scope="module")
def server(tiny_ckpt):
    srv = BothPorts(["--ckpt", str(tiny_ckpt)])
    yield srv
    srv.stop()


def test_standard_health_check_says_serving(server):
    with grpc.insecure_channel(server.grpc_target) as channel:
        stub = health_pb2_grpc.HealthStub(channel)
        for service in ("", SERVICE):  # the server as a whole (the probes' default), and our service by name
            assert stub.Check(health_pb2.HealthCheckRequest(service=service), timeout=10).status == SERVING
        with pytest.raises(grpc.RpcError) as unknown:
            stub.Check(health_pb2.HealthCheckRequest(service="no.such.Service"), timeout=10)
        assert unknown.value.code() is grpc.StatusCode.NOT_FOUND
        watch = stub.Watch(health_pb2.HealthCheckRequest(service=""), timeout=10)
        assert next(watch).status == SERVING
        watch.cancel()


def test_standard_health_list_gives_every_status(server):
    with grpc.insecure_channel(server.grpc_target) as channel:
        listed = health_pb2_grpc.HealthStub(channel).List(health_pb2.HealthListRequest(), timeout=10)
    assert {name: reply.status for name, reply in listed.statuses.items()} == {"": SERVING, SERVICE: SERVING}


class Reflected:
    """A client built from server reflection alone: the service's descriptors and message classes as served."""

    def __init__(self, channel: grpc.Channel) -> None:
        self.channel = channel
        self.pool = descriptor_pool.DescriptorPool(ProtoReflectionDescriptorDatabase(channel))

    def services(self) -> list[str]:
        return sorted(ProtoReflectionDescriptorDatabase(self.channel).get_services())

    def call(self, method: str, **fields) -> object:
        """Call a unary `package.Service.Method` with a request built from its reflected type."""
        service, _, name = method.rpartition(".")
        m = self.pool.FindServiceByName(service).FindMethodByName(name)
        request_cls = message_factory.GetMessageClass(m.input_type)
        reply_cls = message_factory.GetMessageClass(m.output_type)
        rpc = self.channel.unary_unary(f"/{service}/{name}", request_serializer=request_cls.SerializeToString,
                                       response_deserializer=reply_cls.FromString)
        return rpc(request_cls(**fields), timeout=10)


def test_reflection_serves_our_schema_to_a_client_without_it(server, meta):
    with grpc.insecure_channel(server.grpc_target) as channel:
        reflected = Reflected(channel)
        services = reflected.services()
        assert SERVICE in services and "grpc.health.v1.Health" in services, services
        session = reflected.pool.FindServiceByName(SERVICE).FindMethodByName("Session")
        assert session.client_streaming and session.server_streaming
        assert session.input_type.full_name == "contextflow.v1.Request"
        metadata = reflected.call(f"{SERVICE}.Metadata")
        assert (metadata.protocol, list(metadata.cameras), metadata.state_dim) == (
            "contextflow/1", list(meta.cameras), meta.state_dim)
        assert reflected.call(f"{SERVICE}.Health").status == "ok"
        assert reflected.call("grpc.health.v1.Health.Check").status == SERVING


def _reflect(channel: grpc.Channel, **request) -> reflection_pb2.ServerReflectionResponse:
    """One ServerReflectionRequest on a stream of its own: its one response."""
    stub = reflection_pb2_grpc.ServerReflectionStub(channel)
    (reply,) = stub.ServerReflectionInfo(iter([reflection_pb2.ServerReflectionRequest(**request)]), timeout=10)
    return reply


@pytest.mark.parametrize("method", [f"{SERVICE}.Session", f"{SERVICE}.Metadata", "grpc.health.v1.Health.List"])
def test_reflection_finds_a_method_by_its_name(server, method):
    # what `grpcurl describe contextflow.v1.ContextFlow.Session` asks first: file_containing_symbol of the method
    with grpc.insecure_channel(server.grpc_target) as channel:
        reply = _reflect(channel, file_containing_symbol=method)
        assert reply.WhichOneof("message_response") == "file_descriptor_response", reply.error_response
        assert reply.original_request.file_containing_symbol == method  # the request as sent
        pool = descriptor_pool.DescriptorPool(ProtoReflectionDescriptorDatabase(channel))  # a fresh client: no cache
        found = pool.FindMethodByName(method)
        assert found.full_name == method
        unknown = _reflect(channel, file_containing_symbol=f"{SERVICE}.NoSuchMethod")
        assert unknown.error_response.error_code == grpc.StatusCode.NOT_FOUND.value[0]
    if method.endswith("Session"):
        assert found.client_streaming and found.server_streaming
        assert found.input_type.full_name == "contextflow.v1.Request"


@pytest.mark.skipif(shutil.which("grpcurl") is None, reason="grpcurl is not installed")
def test_grpcurl_describes_the_session_method_and_lists_health(server):
    def grpcurl(*args: str) -> str:
        done = subprocess.run(["grpcurl", "-plaintext", *args], capture_output=True, text=True, timeout=30)
        assert done.returncode == 0, done.stderr
        return done.stdout

    assert "rpc Session ( stream .contextflow.v1.Request ) returns ( stream .contextflow.v1.Reply );" in grpcurl(
        server.grpc_target, "describe", f"{SERVICE}.Session")
    listed = grpcurl(server.grpc_target, "grpc.health.v1.Health/List")
    assert '"contextflow.v1.ContextFlow"' in listed and "SERVING" in listed


STANDARD_RPCS = {  # method: how it is called (raw bytes in)
    "/grpc.health.v1.Health/Check": "unary_unary",
    "/grpc.health.v1.Health/List": "unary_unary",
    "/grpc.health.v1.Health/Watch": "unary_stream",
    "/grpc.reflection.v1alpha.ServerReflection/ServerReflectionInfo": "stream_stream",
}


@pytest.mark.parametrize("method", list(STANDARD_RPCS))
def test_undecodable_bytes_to_a_standard_service_are_invalid_argument(server, method):
    frame = b"\xff\xff\xff\xff"  # not protobuf
    with grpc.insecure_channel(server.grpc_target) as channel:
        call = getattr(channel, STANDARD_RPCS[method])(method)  # no serializers: bytes in, bytes out
        with pytest.raises(grpc.RpcError) as refused:
            if STANDARD_RPCS[method] == "unary_unary":
                call(frame, timeout=10)
            elif STANDARD_RPCS[method] == "unary_stream":
                next(call(frame, timeout=10))
            else:
                next(call(iter([frame]), timeout=10))
    failure = refused.value
    assert failure.code() is grpc.StatusCode.INVALID_ARGUMENT, (failure.code(), failure.details())
    assert dict(failure.trailing_metadata())["contextflow-error-code"] == "bad_frame"
    details = failure.details()
    assert details.startswith("bad_frame: expected a serialized grpc.") and "do not parse" in details, details
    assert "<class" not in details and "DecodeError" not in details, details


def test_health_stays_truthful_through_a_drain(tiny_ckpt, meta):
    # Many flow steps: one infer holds the drain open while the probes ask (the drain waits for it).
    srv = BothPorts(["--ckpt", str(tiny_ckpt), "--flow-steps", "1000", "--no-warmup"])
    channel = grpc.insecure_channel(srv.grpc_target)
    try:
        health = health_pb2_grpc.HealthStub(channel)
        watch = health.Watch(health_pb2.HealthCheckRequest(service=""))
        assert next(watch).status == SERVING
        answered: list = []
        with ContextFlowClient(srv.grpc_url) as client:
            client.set_demo(make_episode(meta, seed=1))
            slow = threading.Thread(target=lambda: answered.append(client.infer(make_obs(meta, 0), seed=1)))
            slow.start()
            assert wait_until(lambda: srv.metric('contextflow_requests_total{op="infer"}') == 1, timeout=30)
            srv.proc.send_signal(15)
            assert next(watch).status == NOT_SERVING  # Watch is told at once
            check = health.Check(health_pb2.HealthCheckRequest(service=""), timeout=10)
            listed = health.List(health_pb2.HealthListRequest(), timeout=10)
            legacy = Reflected(channel).call(f"{SERVICE}.Health")
            with pytest.raises(grpc.RpcError) as refused:  # a new session is refused: go to another replica
                next(Reflected(channel).channel.stream_stream(f"/{SERVICE}/Session")(iter(()), timeout=10))
            slow.join(120)
        assert check.status == NOT_SERVING
        assert {name: r.status for name, r in listed.statuses.items()} == {"": NOT_SERVING, SERVICE: NOT_SERVING}
        assert (legacy.serving, legacy.status) == (False, "draining")
        assert refused.value.code() is grpc.StatusCode.UNAVAILABLE
        assert dict(refused.value.trailing_metadata())["contextflow-error-code"] == "overloaded"
        assert answered and answered[0].shape == (meta.action_horizon, meta.action_dim)  # in flight: answered
        assert np.isfinite(answered[0]).all()
        assert srv.proc.wait(60) == 0
    finally:
        channel.close()
        srv.stop()


def _raw_session(channel: grpc.Channel, frames: list[bytes]):
    """A Session stream that sends these bytes as its messages, whatever they are, and yields the replies' bytes."""
    call = channel.stream_stream(f"/{SERVICE}/Session")  # no serializers: bytes in, bytes out
    return call(iter(frames), timeout=30)


@pytest.mark.parametrize("what", ["not protobuf", "bad UTF-8 in a string"])
def test_undecodable_request_is_bad_frame_with_no_internals(server, meta, what):
    from contextflow.protocol import contextflow_pb2 as pb

    if what == "not protobuf":
        frame = b"\xff\xff\xff\xff"
    else:
        frame = pb.Request(infer=pb.Infer(obs=pb.Observation(prompt="ok"))).SerializeToString().replace(
            b"ok", b"\xff\xfe")
    with grpc.insecure_channel(server.grpc_target) as channel:
        replies = _raw_session(channel, [frame])
        assert pb.Reply.FromString(next(replies)).WhichOneof("kind") == "metadata"
        error = pb.Reply.FromString(next(replies)).error  # the error reply, as the websocket's error frame
        assert error.code == "bad_frame" and "contextflow.v1.Request" in error.message, error
        with pytest.raises(grpc.RpcError) as ended:
            next(replies)
        failures = [ended.value]
        if what == "not protobuf":  # (the other parses as MetadataRequest: an unknown field, which proto3 skips)
            with pytest.raises(grpc.RpcError) as refused:
                channel.unary_unary(f"/{SERVICE}/Metadata")(frame, timeout=10)
            failures.append(refused.value)
    for failure in failures:
        assert failure.code() is grpc.StatusCode.INVALID_ARGUMENT
        assert dict(failure.trailing_metadata())["contextflow-error-code"] == "bad_frame"
        details = failure.details()
        assert "bad_frame" in details and "<class" not in details and "DecodeError" not in details, details


def _typed_equals_json(message, value, path: str) -> list[str]:
    """Where the typed ServerMetadata differs from its JSON map (a key with no field counts as a difference)."""
    from google.protobuf.message import Message

    if isinstance(value, dict) and isinstance(message, Message):
        wrong = []
        for key, v in value.items():
            field = message.DESCRIPTOR.fields_by_name.get(key)
            if field is None:
                wrong.append(f"{path}{key}: no typed field")
            elif v is None or v == {}:
                if field.has_presence and message.HasField(key):
                    wrong.append(f"{path}{key}: null in the JSON, set in the message")
            else:
                wrong += _typed_equals_json(getattr(message, key), v, f"{path}{key}.")
        return wrong
    if isinstance(value, dict):  # a map field
        return [] if dict(message) == value else [f"{path[:-1]}: {dict(message)} != {value}"]
    if isinstance(value, list):
        return [] if list(message) == value else [f"{path[:-1]}: {list(message)} != {value}"]
    return [] if message == value else [f"{path[:-1]}: {message!r} != {value!r}"]


def test_server_metadata_types_every_key_of_its_json(server):
    from contextflow.protocol import contextflow_pb2 as pb
    from contextflow.protocol import contextflow_pb2_grpc as pb_grpc

    with grpc.insecure_channel(server.grpc_target) as channel:
        typed = pb_grpc.ContextFlowStub(channel).Metadata(pb.MetadataRequest(), timeout=10)
    import json

    meta = json.loads(typed.json)
    assert _typed_equals_json(typed, meta, "") == []
    assert typed.limits.max_frame_bytes == meta["limits"]["max_frame_bytes"] == 64 << 20  # the default
    assert typed.sampling.flow_steps == typed.flow_steps and not typed.sampling.HasField("prior_dwell_m")
    assert typed.precision == "fp32" and typed.attention == meta["attention"]
    assert typed.HasField("semantics") == bool(meta["semantics"])


def test_null_and_empty_metadata_values_are_unset_fields():
    from contextflow.protocol.grpc_wire import metadata_proto

    typed = metadata_proto({"protocol": "contextflow/1", "semantics": {}, "weights": "random",
                            "sampling": {"flow_steps": 10, "prior_dwell_m": None, "prior_track_m": 0.01},
                            "limits": {"max_frame_bytes": 1024, "a_later_limit": 3}, "a_later_key": [1]})
    assert not typed.HasField("semantics") and typed.limits.max_frame_bytes == 1024
    assert not typed.sampling.HasField("prior_dwell_m") and typed.sampling.prior_track_m == 0.01
    assert "a_later_key" in typed.json  # what the message has no field for stays in the JSON
