"""The gRPC messages (protocol/contextflow.proto) as the same request and reply maps the msgpack frames carry.

Both sides speak in the msgpack protocol's maps: the server turns a `Request` into the map a websocket frame would
decode to and hands it to the one request handler; the clients turn their frames' maps into a `Request` and a
`Reply` back into the reply map (or the error). Imported only where gRPC is used: it needs protobuf (and the
generated stubs need grpcio), which the robot-side base install does not have."""

from __future__ import annotations

import json
from typing import Any, Dict, Optional, Union

import numpy as np

from . import contextflow_pb2 as pb
from .codec import array_from_parts
from .errors import ContextFlowError, ValidationError
from .messages import OP_KEY

ERROR_CODE_KEY = "contextflow-error-code"  # trailing metadata of a stream ended with a status (contextflow.proto)
SERVICE = "contextflow.v1.ContextFlow"


# ---------------------------------------------------------------- arrays


def to_tensor(value: Any) -> pb.Tensor:
    arr = np.ascontiguousarray(value)
    return pb.Tensor(dtype=arr.dtype.str, shape=arr.shape, data=arr.tobytes())


def from_tensor(tensor: pb.Tensor) -> np.ndarray:
    """The wire's array rules (dtype string, at most 32 dims, byte length): a refusal is bad_frame."""
    return array_from_parts(tensor.dtype, list(tensor.shape), tensor.data)


def _images(images: Any) -> Dict[str, np.ndarray]:
    return {cam: from_tensor(t) for cam, t in images.items()}


# ---------------------------------------------------------------- server side: Request -> the frame's map


def request_message(request: pb.Request) -> Dict[str, Any]:
    """The map a websocket frame with this request decodes to: set_demo and reset under "op", infer as a plain
    observation frame (so refusals name the same fields: "state", "images.<cam>", "rtc.delay")."""
    op = request.WhichOneof("op")
    if op == "set_demo":
        if not request.set_demo.HasField("demo"):
            return {OP_KEY: "set_demo"}  # -> missing_field demo
        return {OP_KEY: "set_demo", "demo": _episode(request.set_demo.demo)}
    if op == "infer":
        return _observation(request.infer.obs)
    if op == "reset":
        return {OP_KEY: "reset"}
    raise ValidationError("expected one of set_demo, infer, reset in Request.op, got none (an op this server does "
                          "not know?)", OP_KEY, code="unknown_op")


def _episode(demo: pb.Episode) -> Dict[str, Any]:
    out: Dict[str, Any] = {"images": _images(demo.images)}
    for key in ("state", "actions"):
        if demo.HasField(key):
            out[key] = from_tensor(getattr(demo, key))
    if demo.HasField("prompt"):
        out["prompt"] = demo.prompt
    return out


def _observation(obs: pb.Observation) -> Dict[str, Any]:
    out: Dict[str, Any] = {"images": _images(obs.images)}
    if obs.HasField("state"):
        out["state"] = from_tensor(obs.state)
    for key in ("prompt", "seed", "demo_id"):
        if obs.HasField(key):
            out[key] = getattr(obs, key)
    if obs.HasField("rtc"):
        rtc, r = obs.rtc, {}
        if rtc.HasField("prev_actions"):
            r["prev_actions"] = from_tensor(rtc.prev_actions)
        for key in ("delay", "horizon", "beta", "jacobian"):
            if rtc.HasField(key):
                r[key] = getattr(rtc, key)
        out["rtc"] = r
    return out


def reply_proto(op: str, reply: Dict[str, Any]) -> pb.Reply:
    """The Reply for the reply map of a request with this op (infer, set_demo, reset)."""
    if op == "infer":
        t = reply.get("server_timing", {})
        timing = pb.ServerTiming(**{k: t[k] for k in ("infer_ms", "queue_ms", "batch_size", "parse_ms", "total_ms")
                                    if k in t})
        return pb.Reply(infer=pb.InferReply(actions=to_tensor(reply["actions"]), server_timing=timing))
    if op == "set_demo":
        return pb.Reply(set_demo=pb.DemoReply(ok=True, demo_id=reply["demo_id"], cached=reply["cached"],
                                              encode_ms=reply["encode_ms"]))
    return pb.Reply(reset=pb.ResetReply(ok=True))


def error_proto(err: ContextFlowError) -> pb.Reply:
    error = pb.Error(code=err.code, message=err.message)
    if err.field is not None:
        error.field = err.field
    return pb.Reply(error=error)


def metadata_proto(meta: Dict[str, Any]) -> pb.ServerMetadata:
    """The metadata map (the websocket metadata frame's) as ServerMetadata: all of it in `json`, pinned keys typed."""
    spec = meta["demo_spec"]
    return pb.ServerMetadata(
        json=json.dumps(meta), protocol=meta["protocol"], preset=meta["preset"], cameras=meta["cameras"],
        image_size=meta["image_size"], state_dim=meta["state_dim"], action_dim=meta["action_dim"],
        action_horizon=meta["action_horizon"], flow_steps=meta["flow_steps"],
        demo_spec=pb.DemoSpec(frames=spec["frames"], states=spec["states"], actions=spec["actions"]),
        features=meta.get("features") or [], weights=meta.get("weights") or "",
    )


# ---------------------------------------------------------------- client side: the frame's map -> Request


def request_proto(message: Dict[str, Any]) -> pb.Request:
    """The Request for a map the clients send as a frame (client/wire.py): set_demo, reset, or a plain infer."""
    op = message.get(OP_KEY)
    if op == "set_demo":
        d = message["demo"]
        demo = pb.Episode(images={c: to_tensor(v) for c, v in d["images"].items()}, state=to_tensor(d["state"]),
                          actions=to_tensor(d["actions"]))
        if d.get("prompt") is not None:
            demo.prompt = d["prompt"]
        return pb.Request(set_demo=pb.SetDemo(demo=demo))
    if op == "reset":
        return pb.Request(reset=pb.Reset())
    obs = pb.Observation(images={c: to_tensor(v) for c, v in message["images"].items()},
                         state=to_tensor(message["state"]))
    for key in ("prompt", "seed", "demo_id"):
        if message.get(key) is not None:
            setattr(obs, key, message[key])
    rtc = message.get("rtc")
    if rtc is not None:
        obs.rtc.prev_actions.CopyFrom(to_tensor(rtc["prev_actions"]))
        for key in ("delay", "horizon", "beta", "jacobian"):
            if rtc.get(key) is not None:
                setattr(obs.rtc, key, rtc[key])
    return pb.Request(infer=pb.Infer(obs=obs))


def reply_message(reply: pb.Reply) -> Union[Dict[str, Any], ContextFlowError]:
    """The reply map a websocket reply frame would carry, or the error of an error reply."""
    kind = reply.WhichOneof("kind")
    if kind == "infer":
        t = reply.infer.server_timing
        timing = {"infer_ms": t.infer_ms, "queue_ms": t.queue_ms, "batch_size": t.batch_size, "parse_ms": t.parse_ms,
                  "total_ms": t.total_ms}
        return {"actions": from_tensor(reply.infer.actions), "server_timing": timing}
    if kind == "set_demo":
        r = reply.set_demo
        return {"ok": r.ok, "demo_id": r.demo_id, "cached": r.cached, "encode_ms": r.encode_ms}
    if kind == "reset":
        return {"ok": reply.reset.ok}
    if kind == "error":
        e = reply.error
        field: Optional[str] = e.field if e.HasField("field") else None
        return ContextFlowError(e.message, field=field, code=e.code)
    if kind == "metadata":
        return metadata_message(reply.metadata)
    return ContextFlowError(f"expected a reply, got an empty Reply (kind {kind!r})", code="internal")


def metadata_message(meta: pb.ServerMetadata) -> Dict[str, Any]:
    return json.loads(meta.json)
