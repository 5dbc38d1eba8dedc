"""The points docs/PROTOCOL.md decides for clients written from the spec alone (issue 36), one test each, against a
real server on both transports: request ids echoed, demo_id's form and recipe, empty maps and unset messages over
gRPC, dtypes outside §2.2's list, error field paths, which statuses an error reply precedes, and RTC's frozen rows
guided rather than copied."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
from conftest import make_episode, make_obs
from websockets.sync.client import connect

from contextflow.client import ContextFlowClient, wire
from contextflow.protocol import packb, parse_episode, unpackb

grpc = pytest.importorskip("grpc")

from contextflow.protocol import contextflow_pb2 as pb  # noqa: E402
from contextflow.protocol.grpc_wire import reply_message, request_proto, to_tensor  # noqa: E402
from test_grpc import BothPorts, RawSession  # noqa: E402
from test_model_localize import camera  # noqa: E402


@pytest.fixture(scope="module")
def server(tiny_ckpt):
    srv = BothPorts(["--ckpt", str(tiny_ckpt), "--max-frame-bytes", str(4 << 20)])
    yield srv
    srv.stop()


class Websocket:
    """Raw msgpack frames on a websocket: ask(map) -> the reply's map, or the error text frame's JSON."""

    def __init__(self, url: str) -> None:
        self.ws = connect(url, compression=None, max_size=None, legacy=True)
        self.ws.recv()  # the metadata

    def ask(self, frame: dict) -> dict:
        self.ws.send(packb(frame))
        reply = self.ws.recv(timeout=30)
        return json.loads(reply) if isinstance(reply, str) else unpackb(reply)

    def close(self) -> None:
        self.ws.close()


@pytest.fixture
def ws(server):
    conn = Websocket(server.url)
    yield conn
    conn.close()


def _grpc(target: str) -> RawSession:
    """Raw Requests on a Session stream, its metadata read: ask(Request) -> the Reply."""
    conn = RawSession(target)
    next(conn.replies)
    return conn


@pytest.fixture
def rpc(server):
    conn = _grpc(server.grpc_target)
    yield conn
    conn.close()


def _frame(meta, obs: dict | None = None, **extra) -> dict:
    return {**unpackb(wire.infer_frame(obs or make_obs(meta, 0), meta)), **extra}


def _request(meta, obs: dict | None = None, **extra) -> pb.Request:
    return request_proto(_frame(meta, obs, **extra))


def _error(reply: pb.Reply) -> tuple[str, str | None]:
    e = reply.error
    return e.code, e.field if e.HasField("field") else None


def test_request_id_is_echoed_in_replies_and_errors_on_both_transports(ws, rpc, meta):
    demo = unpackb(wire.demo_frame(make_episode(meta, seed=5), meta))
    # websocket: an error frame, a set_demo reply and an infer reply carry the id they were asked with
    refused = ws.ask(_frame(meta, request_id="w-1"))
    assert (refused["error"]["code"], refused["request_id"]) == ("no_demo", "w-1")
    assert ws.ask({**demo, "request_id": "w-2"})["request_id"] == "w-2"
    assert ws.ask(_frame(meta, request_id="w-3"))["request_id"] == "w-3"
    assert "request_id" not in ws.ask(_frame(meta))  # none asked, none echoed
    bad = ws.ask(_frame(meta, request_id=17))
    assert (bad["error"]["code"], bad["error"]["field"]) == ("invalid_field", "request_id") and "request_id" not in bad
    # gRPC: Request.request_id -> Reply.request_id, on errors and replies alike
    assert rpc.ask(_request(meta, request_id="g-1")).request_id == "g-1"
    demo_reply = rpc.ask(request_proto({**demo, "request_id": "g-2"}))
    assert demo_reply.set_demo.ok and demo_reply.request_id == "g-2"
    infer = rpc.ask(_request(meta, request_id="g-3"))
    assert infer.WhichOneof("kind") == "infer" and infer.request_id == "g-3"
    assert reply_message(infer)["request_id"] == "g-3"
    assert not rpc.ask(_request(meta)).HasField("request_id")
    too_long = rpc.ask(_request(meta, request_id="x" * 129))
    assert _error(too_long) == ("invalid_field", "request_id") and not too_long.HasField("request_id")


def test_demo_id_is_64_hex_and_an_empty_one_is_refused_on_both_transports(ws, rpc, meta):
    assert ws.ask(_frame(meta, demo_id=""))["error"]["field"] == "demo_id"
    assert ws.ask(_frame(meta, demo_id=""))["error"]["code"] == "invalid_field"
    request = _request(meta)
    request.infer.obs.demo_id = ""  # set: it has presence
    assert _error(rpc.ask(request)) == ("invalid_field", "demo_id")
    request.infer.obs.demo_id = "A" * 64  # not lowercase hex
    assert _error(rpc.ask(request)) == ("invalid_field", "demo_id")
    request.infer.obs.demo_id = "0" * 64  # the right form, but never held
    assert _error(rpc.ask(request)) == ("no_demo", "demo_id")


def _documented_demo_id(episode) -> str:
    """docs/PROTOCOL.md §10's recipe, written out from the text."""
    h = hashlib.sha256()
    for cam in sorted(episode.images):
        a = np.ascontiguousarray(episode.images[cam])
        h.update(f"{cam}|{a.dtype.str}|{tuple(a.shape)}|".encode() + a.tobytes())
    for a in (episode.state, episode.actions):
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype.str}|{tuple(a.shape)}|".encode() + a.tobytes())
    h.update(episode.prompt.encode())
    for cam in sorted(episode.calibration):
        a = np.ascontiguousarray(episode.calibration[cam])
        h.update(f"calibration/{cam}|{a.dtype.str}|{tuple(a.shape)}|".encode() + a.tobytes())
    return h.hexdigest()


def test_demo_id_is_the_documented_hash_of_the_demo_as_the_server_holds_it(server, meta):
    episode = make_episode(meta, seed=6, steps=300)  # more steps than demo_spec: the server subsamples
    episode.calibration = {meta.cameras[0]: camera(meta.image_size[0]).projection}  # the recipe's last part too
    ids = []
    for url in (server.url, server.grpc_url):
        with ContextFlowClient(url) as client:
            ids.append(client.set_demo(episode)["demo_id"])
    held = parse_episode(episode.to_wire(), meta)
    assert ids[0] == ids[1] == _documented_demo_id(held)
    uncalibrated = parse_episode(make_episode(meta, seed=6, steps=300).to_wire(), meta)
    assert _documented_demo_id(uncalibrated) != ids[0]  # the calibration is part of the key
    # the shape text is Python's tuple, as §10's examples print it (the recipe above writes tuple(shape))
    text = (Path(__file__).resolve().parents[1] / "docs" / "PROTOCOL.md").read_text()
    assert held.state.shape == (128, meta.state_dim)
    assert f'"<f4|{tuple(held.state.shape)}|"' in text and '"calibration/<cam>|<f8|(3, 4)|"' in text


def test_an_empty_map_and_an_unset_message_are_absent_over_grpc(ws, rpc, meta):
    empty = _request(meta)
    empty.infer.obs.images.clear()
    assert _error(rpc.ask(empty)) == ("missing_field", "images")
    assert (ws.ask(_frame(meta, images={}))["error"]["field"]) == f"images.{meta.cameras[0]}"  # a map: the camera
    assert _error(rpc.ask(pb.Request(infer=pb.Infer()))) == ("missing_field", "obs")
    assert ws.ask({"op": "infer"})["error"]["field"] == "obs"
    demo = request_proto(unpackb(wire.demo_frame(make_episode(meta, seed=7), meta)))
    demo.set_demo.demo.images.clear()
    assert _error(rpc.ask(demo)) == ("missing_field", "demo.images")


@pytest.mark.parametrize("dtype", ["<U1", "|S4"])
def test_dtypes_outside_the_list_decode_and_the_field_refuses_them(ws, rpc, meta, dtype):
    state = np.zeros(meta.state_dim, dtype=dtype)
    obs = {**make_obs(meta, 0), "state": state}  # as sent, not through the client's own check
    reply = ws.ask(obs)
    assert (reply["error"]["code"], reply["error"]["field"]) == ("invalid_field", "state")
    assert _error(rpc.ask(request_proto(obs))) == ("invalid_field", "state")
    images = _request(meta)
    images.infer.obs.images[meta.cameras[0]].CopyFrom(to_tensor(np.zeros((*meta.image_size, 3), dtype)))
    assert _error(rpc.ask(images)) == ("invalid_field", f"images.{meta.cameras[0]}")


def test_error_fields_are_websocket_key_paths_on_grpc(rpc, ws, meta):
    rtc = {"prev_actions": np.zeros((10, meta.action_dim), np.float32), "horizon": 5}  # no delay
    assert _error(rpc.ask(_request(meta, rtc=rtc))) == ("missing_field", "rtc.delay")
    assert ws.ask(_frame(meta, rtc=rtc))["error"]["field"] == "rtc.delay"
    demo = request_proto(unpackb(wire.demo_frame(make_episode(meta, seed=9), meta)))
    demo.set_demo.demo.images[meta.cameras[0]].CopyFrom(to_tensor(np.zeros((8, 5, 5), np.uint8)))
    assert _error(rpc.ask(demo)) == ("invalid_field", f"demo.images.{meta.cameras[0]}")


def test_an_oversized_grpc_message_ends_the_stream_with_no_error_reply_before_it(server, meta):
    rpc = _grpc(server.grpc_target)
    try:
        big = _request(meta)
        big.infer.obs.images[meta.cameras[0]].CopyFrom(to_tensor(np.zeros((1500, 1500, 3), np.uint8)))  # > 4 MiB
        rpc.requests.put(big)
        with pytest.raises(grpc.RpcError) as ended:
            next(rpc.replies)  # the status comes first: no error reply for a message the server never saw
        assert ended.value.code() is grpc.StatusCode.RESOURCE_EXHAUSTED
        assert "contextflow-error-code" not in dict(ended.value.trailing_metadata() or ())
    finally:
        rpc.close()


def test_rtc_frozen_rows_are_guided_toward_prev_actions_not_copied(server, meta):
    assert "rtc" in meta.extra["features"]
    with ContextFlowClient(server.grpc_url) as client:
        client.set_demo(make_episode(meta, seed=10))
        obs = make_obs(meta, 3)
        plain = client.infer(obs, seed=4)
        prev = plain[5:] + 0.5  # the "previous chunk": away from what plain sampling gives
        d = 5
        guided = client.infer(obs, seed=4, rtc={"prev_actions": prev, "delay": d, "horizon": 10})
    frozen = slice(0, d)
    assert not np.array_equal(guided[frozen], prev[frozen])  # not copied
    off_guided = np.abs(guided[frozen] - prev[frozen]).mean()
    off_plain = np.abs(plain[frozen] - prev[frozen]).mean()
    assert off_guided < off_plain, (off_guided, off_plain)  # but pulled toward them
