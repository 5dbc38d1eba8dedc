"""Every refused input gets the pinned error frame (or a close with a reason for broken frames), and neither the
offending session nor anybody else's answers are harmed."""

from __future__ import annotations

import json

import msgpack
import numpy as np
import pytest
from conftest import ServerProcess, make_episode, make_obs
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from contextflow.client import ContextFlowClient
from contextflow.protocol import make_set_demo, packb, parse_episode, unpackb

MAX_FRAME = 256 * 1024


@pytest.fixture(scope="module")
def server(tiny_ckpt):
    srv = ServerProcess(["--ckpt", str(tiny_ckpt), "--max-frame-bytes", str(MAX_FRAME)])
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def witness(server, meta):
    """Another robot, served throughout: its answer must never change."""
    client = ContextFlowClient(server.url)
    client.set_demo(make_episode(meta, seed=1))
    obs = make_obs(meta, 0)
    before = client.infer(obs, seed=0)
    yield lambda: np.testing.assert_array_equal(client.infer(obs, seed=0), before)
    client.close()


@pytest.fixture
def session(server, meta):
    """A raw websocket session that already holds a demo."""
    with connect(server.url, compression=None, max_size=None) as ws:
        ws.recv()
        ws.send(packb(make_set_demo(parse_episode(make_episode(meta, seed=2).to_wire(), meta))))
        assert unpackb(ws.recv())["ok"]
        yield ws


def error_of(ws) -> dict:
    reply = ws.recv(timeout=10)
    assert isinstance(reply, str), f"expected an error text frame, got {unpackb(reply)!r}"
    body = json.loads(reply)
    assert set(body) == {"error"} and set(body["error"]) == {"code", "message", "field"}
    return body["error"]


def still_serves(ws, meta) -> None:
    ws.send(packb(make_obs(meta, 1)))
    reply = unpackb(ws.recv(timeout=10))
    assert reply["actions"].shape == (50, 7) and np.isfinite(reply["actions"]).all()


def obs_with(meta, **changes) -> dict:
    obs = make_obs(meta, 0)
    obs.update(changes)
    return obs


def demo_with(meta, **changes) -> dict:
    return {"op": "set_demo", "demo": {**make_episode(meta, 3).to_wire(), **changes}}


def array_map(data: bytes, dtype: str, shape: list[int]) -> dict:
    """An array in openpi's encoding, built by hand so it can lie."""
    return {b"__ndarray__": True, b"data": data, b"dtype": dtype, b"shape": shape}


def cam(meta, i: int) -> str:
    return meta.cameras[i]


REFUSED = {  # name: (frame builder(meta), code, field)
    "unknown_op": (lambda m: {"op": "fly"}, "unknown_op", "op"),
    "frame_not_a_map": (lambda m: [1, 2, 3], "invalid_field", "frame"),
    "state_wrong_type": (lambda m: obs_with(m, state="up"), "invalid_field", "state"),
    "state_wrong_length": (lambda m: obs_with(m, state=np.zeros(3, np.float32)), "invalid_field", "state"),
    "nan_state": (lambda m: obs_with(m, state=np.full(8, np.nan, np.float32)), "invalid_field", "state"),
    "inf_state": (lambda m: obs_with(m, state=np.full(8, np.inf, np.float32)), "invalid_field", "state"),
    "missing_state": (lambda m: {"images": make_obs(m, 0)["images"]}, "missing_field", "state"),
    "images_not_a_map": (lambda m: obs_with(m, images=[1, 2]), "invalid_field", "images"),
    "unknown_camera": (
        lambda m: obs_with(m, images={**make_obs(m, 0)["images"], "periscope": np.zeros((32, 32, 3), np.uint8)}),
        "unknown_camera", "images.periscope",
    ),
    "missing_camera": (
        lambda m: obs_with(m, images={cam(m, 0): np.zeros((32, 32, 3), np.uint8)}), "missing_field", None,
    ),
    "float_image": (
        lambda m: obs_with(m, images={c: np.zeros((32, 32, 3), np.float32) for c in m.cameras}), "invalid_field", None,
    ),
    "image_rank_2": (
        lambda m: obs_with(m, images={c: np.zeros((32, 32), np.uint8) for c in m.cameras}), "invalid_field", None,
    ),
    "image_too_large": (
        lambda m: obs_with(m, images={c: np.zeros((4096, 4, 3), np.uint8) for c in m.cameras}), "invalid_field", None,
    ),
    "seed_not_int": (lambda m: obs_with(m, seed="seven"), "invalid_field", "seed"),
    "negative_seed": (lambda m: obs_with(m, seed=-1), "invalid_field", "seed"),
    "prompt_not_str": (lambda m: obs_with(m, prompt=12), "invalid_field", "prompt"),
    "unknown_demo_id": (lambda m: obs_with(m, demo_id="0" * 64), "no_demo", "demo_id"),
    "infer_without_obs": (lambda m: {"op": "infer"}, "missing_field", "obs"),
    "set_demo_without_demo": (lambda m: {"op": "set_demo"}, "missing_field", "demo"),
    "demo_nan_actions": (
        lambda m: demo_with(m, actions=np.full((40, 7), np.nan, np.float32)), "invalid_field", "demo.actions",
    ),
    "demo_length_mismatch": (
        lambda m: demo_with(m, actions=np.zeros((39, 7), np.float32)), "invalid_field", "demo.actions",
    ),
    "demo_wrong_action_dim": (
        lambda m: demo_with(m, actions=np.zeros((40, 5), np.float32)), "invalid_field", "demo.actions",
    ),
    # finite but far beyond the checkpoint's normalization (issue 24): refused before they reach the model
    "huge_state": (lambda m: obs_with(m, state=np.full(8, 3e38, np.float32)), "invalid_field", "state"),
    "huge_state_under_op_infer": (
        lambda m: {"op": "infer", "obs": obs_with(m, state=np.full(8, -3e38, np.float32))}, "invalid_field",
        "obs.state",
    ),
    "huge_rtc_prev_actions": (
        lambda m: obs_with(m, rtc={"prev_actions": np.full((10, 7), 3e38, np.float32), "delay": 2, "horizon": 5}),
        "invalid_field", "rtc.prev_actions",
    ),
    "demo_huge_state": (
        lambda m: demo_with(m, state=np.full((40, 8), 3e38, np.float32)), "invalid_field", "demo.state",
    ),
    "demo_huge_actions": (
        lambda m: demo_with(m, actions=np.full((40, 7), 1e30, np.float32)), "invalid_field", "demo.actions",
    ),
    "carried_huge_demo": (
        lambda m: obs_with(m, demo={**make_episode(m, 3).to_wire(), "state": np.full((40, 8), 3e38, np.float32)}),
        "invalid_field", "demo.state",
    ),
    "demo_inside_op_infer": (  # would be silently ignored: refused instead (docs/PROTOCOL.md §5)
        lambda m: {"op": "infer", "obs": obs_with(m, demo=make_episode(m, 3).to_wire())}, "invalid_field", "obs.demo",
    ),
    "demo_unknown_camera": (
        lambda m: demo_with(m, images={"periscope": np.zeros((2, 32, 32, 3), np.uint8)}),
        "unknown_camera", "demo.images.periscope",
    ),
}


@pytest.mark.parametrize("case", sorted(REFUSED))
def test_refused_request_keeps_the_session(case, server, session, meta, witness):
    build, code, field = REFUSED[case]
    session.send(packb(build(meta)))
    err = error_of(session)
    assert err["code"] == code, err
    if field is not None:
        assert err["field"] == field, err
    assert err["message"]
    still_serves(session, meta)
    witness()


BROKEN = {  # frames that are not well-formed: error frame, then a close with a reason
    "malformed_msgpack": b"\xc1\xff\x00",
    "truncated_msgpack": packb({"state": np.zeros(8, np.float32)})[:-3],
    "object_dtype": msgpack.packb({"state": array_map(b"\0" * 8, "|O", [1])}),
    "shape_data_mismatch": msgpack.packb({"state": array_map(b"\0" * 4, "<f4", [8])}),
    "complex_dtype": msgpack.packb({"state": array_map(b"\0" * 64, "<c8", [8])}),
    "extension_type": msgpack.packb({"state": msgpack.ExtType(5, b"boom")}),
}


@pytest.mark.parametrize("case", sorted(BROKEN))
def test_broken_frame_closes_with_a_reason(case, server, session, meta, witness):
    session.send(BROKEN[case])
    assert error_of(session)["code"] == "bad_frame"
    with pytest.raises(ConnectionClosed) as info:
        session.recv(timeout=10)
    assert info.value.rcvd.code == 1008 and info.value.rcvd.reason.startswith("bad_frame")
    witness()


def test_text_frame_closes_with_a_reason(server, session, witness):
    session.send("hello")
    assert error_of(session)["code"] == "bad_frame"
    with pytest.raises(ConnectionClosed) as info:
        session.recv(timeout=10)
    assert info.value.rcvd.code == 1008
    witness()


def test_oversized_frame_closes_1009(server, session, meta, witness):
    before = server.metric('contextflow_errors_total{code="frame_too_large"}')
    session.send(packb({"junk": np.zeros(MAX_FRAME + 1, np.uint8)}))
    with pytest.raises(ConnectionClosed) as info:
        session.recv(timeout=10)
    assert info.value.rcvd.code == 1009 and info.value.rcvd.reason
    witness()
    assert server.metric('contextflow_errors_total{code="frame_too_large"}') == before + 1


def test_client_shrinks_large_images_before_sending(server, meta):
    with ContextFlowClient(server.url) as client:
        assert client.meta.limits.max_frame_bytes == MAX_FRAME
        client.set_demo(make_episode(meta, seed=4))
        big = obs_with(meta, images={c: np.zeros((1024, 1024, 3), np.uint8) for c in meta.cameras})  # 6 MB raw
        assert client.infer(big).shape == (50, 7)  # resized to the model's size here: well under the limit


def test_client_refuses_an_oversized_frame_before_sending(server, meta):
    from contextflow.client import FrameTooLargeError
    from contextflow.client.wire import check_size

    with ContextFlowClient(server.url) as client:
        with pytest.raises(FrameTooLargeError):
            check_size(bytes(MAX_FRAME + 1), client.meta)
        check_size(bytes(MAX_FRAME), client.meta)


def test_large_images_are_resized(server, session, meta):
    obs = obs_with(meta, images={c: np.zeros((120, 160, 3), np.uint8) for c in meta.cameras})
    session.send(packb(obs))
    assert unpackb(session.recv(timeout=10))["actions"].shape == (50, 7)


def test_errors_are_counted_by_code(server, session):
    before = server.metric('contextflow_errors_total{code="unknown_op"}')
    session.send(packb({"op": "teleport"}))
    error_of(session)
    assert server.metric('contextflow_errors_total{code="unknown_op"}') == before + 1


frames = st.one_of(
    st.binary(max_size=300),
    st.recursive(
        st.one_of(st.none(), st.booleans(), st.integers(-(2**63), 2**64 - 1), st.floats(), st.text(max_size=20),
                  st.binary(max_size=20)),
        lambda inner: st.one_of(
            st.lists(inner, max_size=4),
            st.dictionaries(st.sampled_from(["op", "images", "state", "prompt", "seed", "obs", "demo", "demo_id",
                                             "observation/image", "observation/state", b"__ndarray__", b"data",
                                             b"dtype", b"shape"]), inner, max_size=5),
        ),
        max_leaves=12,
    ).map(lambda obj: msgpack.packb(obj, use_bin_type=True)),
)


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(frame=frames)
def test_fuzzed_frames_never_hurt_the_server(server, frame):
    with connect(server.url, compression=None, max_size=None) as ws:
        ws.recv()
        ws.send(frame)
        try:
            reply = ws.recv(timeout=10)
        except ConnectionClosed as closed:
            assert closed.rcvd is not None and closed.rcvd.code in (1008, 1009)
            return
        assert isinstance(reply, str)  # nothing here holds a demo or valid images: always refused
        assert set(json.loads(reply)["error"]) == {"code", "message", "field"}


def test_server_is_healthy_after_all_that(server, witness):
    assert server.get("/healthz")[0] == 200
    assert server.proc.poll() is None
    assert server.metric('contextflow_errors_total{code="internal"}') == 0, server.log()[-3000:]
    witness()
