"""The codec: openpi's array layout byte for byte, decoding with one copy (msgpack's), and every refusal."""

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from contextflow.protocol import ProtocolError, packb, unpackb

DTYPES = st.sampled_from(["<f4", "<f8", "<f2", "|u1", "|i1", "<i2", "<u2", "<i4", "<u4", "<i8", "<u8", "|b1", ">f4", ">i4"])


@settings(max_examples=150, deadline=None)
@given(DTYPES.flatmap(lambda dt: hnp.arrays(np.dtype(dt), hnp.array_shapes(min_dims=0, max_dims=4, min_side=0, max_side=5))))
def test_array_round_trip_every_dtype_and_shape(arr):
    out = unpackb(packb({"x": arr}))["x"]
    assert out.dtype == arr.dtype and out.shape == arr.shape
    np.testing.assert_array_equal(out, arr)


@settings(max_examples=50, deadline=None)
@given(hnp.arrays(np.float32, hnp.array_shapes(min_dims=2, max_dims=3, min_side=1, max_side=6)))
def test_non_contiguous_arrays_travel_in_c_order(arr):
    view = arr.T
    np.testing.assert_array_equal(unpackb(packb(view)), view)


@pytest.mark.parametrize("value", [np.float32(1.5), np.int64(-3), np.uint8(200), np.bool_(True)])
def test_numpy_scalars_round_trip(value):
    # (np.float64 subclasses float, so msgpack sends it as a plain float, as openpi does.)
    out = unpackb(packb(value))
    assert type(out) is type(value) and out == value


def test_nested_structures_round_trip():
    msg = {"images": {"a": np.zeros((2, 2, 3), np.uint8)}, "prompt": "pick", "n": [1, 2.5, None, True], "b": b"raw"}
    out = unpackb(packb(msg))
    assert out["prompt"] == "pick" and out["n"] == [1, 2.5, None, True] and out["b"] == b"raw"
    assert out["images"]["a"].shape == (2, 2, 3)


def test_golden_bytes_of_the_openpi_layout():
    arr = np.array([1, 2], dtype="<u2")
    expected = (
        b"\x84"  # map of 4
        b"\xc4\x0b__ndarray__\xc3"  # bin key (not str!) -> True
        b"\xc4\x04data\xc4\x04\x01\x00\x02\x00"
        b"\xc4\x05dtype\xa3<u2"
        b"\xc4\x05shape\x91\x02"
    )
    assert packb(arr) == expected
    scalar = packb(np.float32(0.5))
    assert scalar == b"\x83\xc4\x0d__npgeneric__\xc3\xc4\x04data\xcb?\xe0\x00\x00\x00\x00\x00\x00\xc4\x05dtype\xa3<f4"


def test_str_keyed_map_is_not_an_array():
    frame = msgpack.packb({"__ndarray__": True, "data": b"\x00\x00\x80?", "dtype": "<f4", "shape": [1]})
    out = unpackb(frame)
    assert isinstance(out, dict) and out["__ndarray__"] is True


def test_decoding_copies_each_array_once_and_is_read_only():
    """What protocol/codec.py claims: msgpack copies an array's bytes out of the frame (one copy: the array shares no
    memory with the frame), and the array is a read-only view on that copy (no second one)."""
    frame = packb({"x": np.arange(1000, dtype=np.float32)})
    out = unpackb(frame)["x"]
    assert not out.flags.writeable and not out.flags.owndata
    assert not np.shares_memory(out, np.frombuffer(frame, np.uint8))  # msgpack's copy
    base = out.base
    while isinstance(base, np.ndarray):
        base = base.base
    assert type(base) is bytes and len(base) == out.nbytes  # on that copy itself, the array's bytes and no more
    assert np.shares_memory(out, np.frombuffer(base, np.uint8))


def test_an_array_from_its_parts_is_a_view_on_the_bytes_given():
    """array_from_parts (the msgpack decoder's and the gRPC Tensor's) makes no copy of its own."""
    from contextflow.protocol.codec import array_from_parts

    data = np.arange(24, dtype="<i4").tobytes()
    out = array_from_parts("<i4", [2, 3, 4], data)
    assert np.shares_memory(out, np.frombuffer(data, np.uint8)) and not out.flags.writeable
    np.testing.assert_array_equal(out, np.arange(24).reshape(2, 3, 4))


@pytest.mark.parametrize("dtype", ["|O", "|V8", "<c8", "<c16"])
def test_forbidden_dtypes_refused_on_decode(dtype):
    frame = msgpack.packb({b"__ndarray__": True, b"data": b"\x00" * 16, b"dtype": dtype, b"shape": [1]})
    with pytest.raises(ProtocolError, match="not allowed|unknown dtype"):
        unpackb(frame)


def test_structured_dtype_refused():
    frame = msgpack.packb({b"__ndarray__": True, b"data": b"\x00" * 8, b"dtype": "[('a', '<f4')]", b"shape": [1]})
    with pytest.raises(ProtocolError):
        unpackb(frame)


@pytest.mark.parametrize("arr", [np.array([object()]), np.zeros(2, np.complex64), np.zeros(2, "V4")])
def test_forbidden_dtypes_refused_on_encode(arr):
    with pytest.raises(ProtocolError, match="not allowed"):
        packb(arr)


def test_unknown_ext_type_refused():
    with pytest.raises(ProtocolError, match="extension type 42"):
        unpackb(msgpack.packb({"x": msgpack.ExtType(42, b"evil")}))


@pytest.mark.parametrize("obj", [
    lambda ts: [ts], lambda ts: ts, lambda ts: {"a": ts}, lambda ts: {ts: 1}, lambda ts: {"a": [1, {"b": [ts]}]},
    lambda ts: [[[{"x": ts}]]],
], ids=["in list", "top level", "map value", "map key", "nested", "deep list"])
def test_timestamp_ext_refused(obj):
    # msgpack decodes timestamps itself (ext_hook never sees them): refused wherever they sit, keys included
    with pytest.raises(ProtocolError, match="extension type -1"):
        unpackb(msgpack.packb(obj(msgpack.Timestamp(1, 0))))


@pytest.mark.parametrize("shape,nbytes", [([3], 8), ([2, 2], 4), ([1], 0), ([10**12, 10**12], 4)])
def test_shape_and_byte_length_must_agree(shape, nbytes):
    frame = msgpack.packb({b"__ndarray__": True, b"data": b"\x00" * nbytes, b"dtype": "<f4", b"shape": shape})
    with pytest.raises(ProtocolError, match="needs .* bytes"):
        unpackb(frame)


@pytest.mark.parametrize("shape", [[-1], ["2"], 5, [1.5], [True]])
def test_bad_shapes_refused(shape):
    frame = msgpack.packb({b"__ndarray__": True, b"data": b"\x00" * 4, b"dtype": "<f4", b"shape": shape})
    with pytest.raises(ProtocolError, match="shape"):
        unpackb(frame)


def test_frame_over_limit_refused():
    frame = packb(np.zeros(1000, np.uint8))
    with pytest.raises(ProtocolError, match="exceeds the limit") as info:
        unpackb(frame, max_bytes=500)
    assert info.value.code == "frame_too_large"


@pytest.mark.parametrize("frame", [b"\xc1", b"\x91", b"\x92\x01", b"\x01\x02", b"\x91" * 5000 + b"\x01", "text"])
def test_malformed_frames_refused(frame):
    with pytest.raises(ProtocolError):
        unpackb(frame)


def test_nothing_is_unpickled():
    import pickle

    payload = pickle.dumps(np.zeros(2))
    frame = msgpack.packb({b"__ndarray__": True, b"data": payload, b"dtype": "|O", b"shape": [1]})
    with pytest.raises(ProtocolError):
        unpackb(frame)
