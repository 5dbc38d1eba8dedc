"""The gRPC messages (protocol/contextflow.proto) as the same request and reply maps the msgpack frames carry.

Both sides speak in the msgpack protocol's maps: the server turns a `Request` into the map a websocket frame would
decode to and hands it to the one request handler; the clients turn their frames' maps into a `Request` and a
`Reply` back into the reply map (or the error). Imported only where gRPC is used: it needs protobuf (and the
generated stubs need grpcio), which the robot-side base install does not have."""

from __future__ import annotations

import json
from functools import lru_cache
from typing import Any, Dict, Optional, Tuple, Union

import numpy as np

from . import contextflow_pb2 as pb
from .codec import array_from_parts
from .errors import ContextFlowError, ValidationError
from .messages import OP_KEY, OPS, PLAIN_OP, REQUEST_ID_KEY

ERROR_CODE_KEY = "contextflow-error-code"  # trailing metadata of a stream ended with a status (contextflow.proto)
SERVICE = "contextflow.v1.ContextFlow"


# ---------------------------------------------------------------- arrays


def to_tensor(value: Any) -> pb.Tensor:
    tensor = pb.Tensor()
    _fill_tensor(tensor, value)
    return tensor


def _fill_tensor(tensor: pb.Tensor, value: Any) -> None:
    arr = np.ascontiguousarray(value)
    tensor.dtype, tensor.data = arr.dtype.str, arr.tobytes()
    tensor.shape.extend(arr.shape)


def from_tensor(tensor: pb.Tensor) -> np.ndarray:
    """The wire's array rules (dtype string, at most 32 dims, byte length): a refusal is bad_frame."""
    return array_from_parts(tensor.dtype, list(tensor.shape), tensor.data)


# ---------------------------------------------------------------- messages <-> maps, by field name
# Each op's field in Request and Reply is named for the op (messages.OPS), and every message's fields for the map's
# keys, so these conversions go by name: an op added to OPS and contextflow.proto needs nothing here.

_SCALAR, _OPTIONAL, _LIST, _TENSOR, _TENSORS, _MESSAGE = range(6)


@lru_cache(maxsize=None)
def _fields(descriptor: Any) -> Tuple[Tuple[str, int], ...]:
    """(name, kind) of each field of a message type, in the .proto's order (the map's key order)."""
    out = []
    for f in descriptor.fields:
        sub = f.message_type
        if sub is not None and sub.GetOptions().map_entry:
            out.append((f.name, _TENSORS))  # the only maps: camera -> Tensor
        elif sub is not None and f.is_repeated:
            raise TypeError(f"{descriptor.full_name}.{f.name}: repeated messages have no map form here")
        elif sub is not None:
            out.append((f.name, _TENSOR if sub.name == "Tensor" else _MESSAGE))
        else:
            out.append((f.name, _LIST if f.is_repeated else _OPTIONAL if f.has_presence else _SCALAR))
    return tuple(out)


def _to_map(message: Any) -> Dict[str, Any]:
    """A message as the msgpack map: Tensors as arrays. A field with presence (a message, an `optional` scalar)
    that is unset is no key, so the validators refuse it as they refuse a websocket frame without it."""
    out: Dict[str, Any] = {}
    for name, kind in _fields(message.DESCRIPTOR):
        value = getattr(message, name)
        if kind == _SCALAR:
            out[name] = value
        elif kind == _LIST:
            out[name] = list(value)
        elif kind == _TENSORS:
            if value:  # proto3 cannot tell an empty map from none: both are absent (PROTOCOL.md §18.2)
                out[name] = {key: from_tensor(t) for key, t in value.items()}
        elif message.HasField(name):
            out[name] = from_tensor(value) if kind == _TENSOR else _to_map(value) if kind == _MESSAGE else value
    return out


def _fill(message: Any, d: Dict[str, Any]) -> None:
    """Set the fields of `message` from a msgpack map: the keys that name its fields; a None or absent one is left
    unset. In place, submessages included (building them apart and passing them in copies each one: the Request of
    an observation took 21 us that way, 8 in place)."""
    for name, kind in _fields(message.DESCRIPTOR):
        value = d.get(name)
        if value is None:
            continue
        if kind == _TENSOR:
            _fill_tensor(getattr(message, name), value)
        elif kind == _TENSORS:
            tensors = getattr(message, name)
            for key, v in value.items():
                _fill_tensor(tensors[key], v)
        elif kind == _MESSAGE:
            sub = getattr(message, name)
            sub.SetInParent()  # present even when the map is empty
            _fill(sub, value)
        elif kind == _LIST:
            getattr(message, name).extend(value)
        else:
            setattr(message, name, value)


# ---------------------------------------------------------------- server side: Request -> the frame's map


def request_message(request: pb.Request) -> Dict[str, Any]:
    """The map a websocket frame with this request decodes to: infer as a plain observation frame (so refusals name
    the same fields: "state", "images.<cam>", "rtc.delay"), the other ops under "op"."""
    rid = {REQUEST_ID_KEY: request.request_id} if request.HasField(REQUEST_ID_KEY) else {}
    op = request.WhichOneof("op")
    if op is None:
        raise ValidationError(f"expected one of {', '.join(OPS)} in Request.op, got none (an op this server does "
                              "not know?)", OP_KEY, code="unknown_op")
    if op == PLAIN_OP:  # Infer's one field, the observation
        infer = getattr(request, op)
        if not infer.HasField("obs"):
            raise ValidationError("required field unset: Infer.obs, the observation", "obs", code="missing_field")
        return {**_to_map(infer.obs), **rid}
    return {OP_KEY: op, **_to_map(getattr(request, op)), **rid}


def reply_proto(op: str, reply: Dict[str, Any]) -> pb.Reply:
    """The Reply for the reply map of a request with this op (infer, set_demo, reset)."""
    return _with_op(pb.Reply(), op, reply, reply.get(REQUEST_ID_KEY))


def error_proto(err: ContextFlowError, request_id: Optional[str] = None) -> pb.Reply:
    error = pb.Error(code=err.code, message=err.message)
    if err.field is not None:
        error.field = err.field
    return pb.Reply(error=error, request_id=request_id)


def metadata_proto(meta: Dict[str, Any]) -> pb.ServerMetadata:
    """The metadata map (the websocket metadata frame's) as ServerMetadata: all of it in `json`, and every key the
    message has a field for typed, by name (a null is an unset field; a key it has no field for is in `json` only)."""
    return pb.ServerMetadata(json=json.dumps(meta), **_typed(pb.ServerMetadata.DESCRIPTOR, meta))


def _typed(descriptor: Any, d: Dict[str, Any]) -> Dict[str, Any]:
    """The keyword arguments that build `descriptor`'s message from the map `d`: its fields' keys, nulls dropped."""
    out: Dict[str, Any] = {}
    for name, value in d.items():
        f = descriptor.fields_by_name.get(name)
        if f is None or value is None:
            continue
        sub = f.message_type
        if sub is not None and not sub.GetOptions().map_entry:
            if not value:  # {}: unknown (semantics of a checkpoint without a training record), an unset field
                continue
            value = _typed(sub, value)
        elif f.is_repeated and not isinstance(value, dict):
            value = [v for v in value if v is not None]
        out[name] = value
    return out


# ---------------------------------------------------------------- client side: the frame's map -> Request


def request_proto(message: Dict[str, Any]) -> pb.Request:
    """The Request for a map the clients send as a frame (client/wire.py): a plain one is an infer request."""
    op = message.get(OP_KEY)
    rid = message.get(REQUEST_ID_KEY)
    if op is None:  # infer, the frame its observation: as the frame {"op": "infer", "obs": frame}
        op, message = PLAIN_OP, {"obs": message}
    return _with_op(pb.Request(), op, message, rid)


def _with_op(container: Any, op: str, d: Dict[str, Any], request_id: Optional[str]) -> Any:
    """A Request or Reply with its `op` field (the oneof) set from the map `d`, and the request id."""
    field = getattr(container, op)
    field.SetInParent()
    _fill(field, d)
    if request_id is not None:
        container.request_id = request_id
    return container


def reply_message(reply: pb.Reply) -> Union[Dict[str, Any], ContextFlowError]:
    """The reply map a websocket reply frame would carry, or the error of an error reply."""
    kind = reply.WhichOneof("kind")
    if kind == "error":
        e = reply.error
        field: Optional[str] = e.field if e.HasField("field") else None
        return ContextFlowError(e.message, field=field, code=e.code)
    if kind == "metadata":
        return metadata_message(reply.metadata)
    if kind is None:
        return ContextFlowError(f"expected a reply, got an empty Reply (kind {kind!r})", code="internal")
    out = _infer_map(reply.infer) if kind == PLAIN_OP else _to_map(getattr(reply, kind))
    if not out.get("warnings", True):  # proto3 has no absent list: none is empty, and the websocket reply has no key
        del out["warnings"]
    if reply.HasField(REQUEST_ID_KEY):
        out[REQUEST_ID_KEY] = reply.request_id
    return out


def _infer_map(infer: pb.InferReply) -> Dict[str, Any]:
    """_to_map(InferReply), written out: every robot reads one per control step (bench/grpc_bench.py)."""
    t = infer.server_timing
    out: Dict[str, Any] = {"actions": from_tensor(infer.actions), "server_timing": {
        "infer_ms": t.infer_ms, "queue_ms": t.queue_ms, "batch_size": t.batch_size, "parse_ms": t.parse_ms,
        "total_ms": t.total_ms}}
    if infer.HasField("retarget"):
        out["retarget"] = _to_map(infer.retarget)
    return out


def metadata_message(meta: pb.ServerMetadata) -> Dict[str, Any]:
    return json.loads(meta.json)
