"""protocol.OPS is the one list of wire ops: parse_request, the server's dispatch and metrics, and the gRPC mapping
(by field name) all read it, so a new op cannot be half added."""

from __future__ import annotations

import pytest

from contextflow.protocol import OP_KEY, OPS, PLAIN_OP, Metadata, ValidationError, op_named, parse_request

META = Metadata(preset="tiny", cameras=("image",), image_size=(32, 32), state_dim=8, action_dim=7, action_horizon=50,
                flow_steps=10)


def test_an_unknown_op_is_refused_naming_every_op():
    with pytest.raises(ValidationError) as err:
        parse_request({OP_KEY: "jump"}, META)
    assert err.value.code == "unknown_op" and err.value.field == OP_KEY
    assert err.value.message == "unknown op 'jump'; expected one of 'set_demo', 'infer', 'reset'"
    assert all(repr(name) in err.value.message for name in OPS)


def test_an_op_value_that_is_no_name_is_unknown_not_a_crash():
    for value in ([1], {"a": 1}, 3, b"reset"):
        assert op_named(value) is None
        with pytest.raises(ValidationError, match="unknown op"):
            parse_request({OP_KEY: value}, META)


def test_every_op_is_served():
    pytest.importorskip("torch")
    from contextflow.server.app import App
    from contextflow.server.core import _op_name

    assert set(App.HANDLERS) == {op.request for op in OPS.values()}
    assert [_op_name({OP_KEY: name}) for name in OPS] == list(OPS)
    assert _op_name({"state": []}) == PLAIN_OP and _op_name({OP_KEY: "jump"}) == "unknown"


def test_every_op_has_its_grpc_request_and_reply_field():
    pytest.importorskip("grpc")
    from contextflow.protocol import contextflow_pb2 as pb
    from contextflow.protocol import REQUEST_ID_KEY
    from contextflow.protocol.grpc_wire import request_message

    requests, replies = pb.Request.DESCRIPTOR.fields_by_name, pb.Reply.DESCRIPTOR.fields_by_name
    assert set(requests) == {*OPS, REQUEST_ID_KEY} and set(OPS) <= set(replies)  # the op, and its optional id
    assert all(requests[name].containing_oneof.name == "op" for name in OPS)
    assert request_message(pb.Request(reset=pb.Reset())) == {OP_KEY: "reset"}
    with pytest.raises(ValidationError) as err:
        request_message(pb.Request())
    assert err.value.code == "unknown_op" and "set_demo, infer, reset" in err.value.message
