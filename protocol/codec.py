"""msgpack frames with numpy arrays in openpi's encoding, byte for byte.

An array travels as a map with *bytes* keys: b"__ndarray__": True, b"data": raw C-order bytes,
b"dtype": numpy dtype string ("<f4", "|u1"), b"shape": list of ints. A numpy scalar is
{b"__npgeneric__": True, b"data": value, b"dtype": str}. A map whose keys are *str* "__ndarray__" is a plain map.

Decoding copies each array's bytes once (msgpack hands every `bin` over as its own `bytes`, cut from the frame) and
builds a read-only array on that copy, with no second one; it never unpickles: object, void and complex dtypes,
unknown msgpack extension types, and arrays whose shape disagrees with their byte length are refused. (The one copy
costs what it takes to read the frame: 0.03 ms for two 224 px images, 19 ms for 32 MiB, on the 2-core CI box; a
frame-backed decoder would save that only for demos, which are sent once.)
Decoding is bounded in work and memory: a frame may hold at most `max_elements` msgpack elements (every array and
map, plus the items each holds), counted as they are built, so a frame of a million 1-byte empty arrays is refused
after `max_elements` of them instead of costing ~70x its size in Python objects.
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import Any

import msgpack
import numpy as np

from .errors import ProtocolError

DEFAULT_MAX_FRAME_BYTES = 64 * 1024 * 1024
# Every array and map of a frame, plus the items each holds: an observation or a numpy-encoded demo holds a few
# dozen; a demo sent as nested msgpack lists [T, Ds] holds about T * (Ds + 1) per matrix. Each element costs time
# and memory to build, so this bounds a frame's decoding work (what that comes to: docs/SERVING.md, "Under hostile
# load").
DEFAULT_MAX_FRAME_ELEMENTS = 2**17
_REFUSED_KINDS = ("O", "V", "c")
_MAX_NDIM = 32


def _check_dtype(dtype: np.dtype, where: str) -> np.dtype:
    if dtype.kind in _REFUSED_KINDS or dtype.fields is not None or dtype.subdtype is not None:
        raise ProtocolError(f"dtype {dtype.str} is not allowed (object, void, structured and complex dtypes are refused)", where)
    return dtype


def _encode(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        _check_dtype(obj.dtype, "array")
        data = memoryview(obj).cast("B") if obj.flags.c_contiguous and obj.size else obj.tobytes()
        return {b"__ndarray__": True, b"data": data, b"dtype": obj.dtype.str, b"shape": list(obj.shape)}
    if isinstance(obj, np.generic):
        _check_dtype(obj.dtype, "scalar")
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot encode {type(obj).__name__} (allowed: None, bool, int, float, str, bytes, list, dict, numpy arrays)")


def _parse_dtype(raw: Any) -> np.dtype:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    if not isinstance(raw, str) or len(raw) > 16:
        raise ProtocolError(f"array dtype must be a short numpy dtype string, got {type(raw).__name__}", "dtype")
    return _dtype_of(raw)


@lru_cache(maxsize=256)  # every frame names the same few dtypes; refusals raise, so they are never cached
def _dtype_of(name: str) -> np.dtype:
    try:
        dtype = np.dtype(name)
    except TypeError as exc:
        raise ProtocolError(f"unknown dtype {name!r}", "dtype") from exc
    return _check_dtype(dtype, "dtype")


def _decode(obj: dict) -> Any:
    _refuse_timestamps(obj)
    _refuse_timestamps(obj.values())
    if b"__ndarray__" in obj:
        return array_from_parts(obj.get(b"dtype"), obj.get(b"shape"), obj.get(b"data"))
    if b"__npgeneric__" in obj:
        dtype = _parse_dtype(obj.get(b"dtype"))
        value = obj.get(b"data")
        if not isinstance(value, (bool, int, float, str, bytes)):
            raise ProtocolError(f"scalar data must be a number, got {type(value).__name__}", "data")
        try:
            return dtype.type(value)
        except (TypeError, ValueError, OverflowError) as exc:
            raise ProtocolError(f"scalar {value!r} does not fit dtype {dtype.str}", "data") from exc
    return obj


def array_from_parts(dtype_name: Any, shape: Any, data: Any) -> np.ndarray:
    """An array from its dtype string, shape (list of ints) and raw C-order bytes, with the wire's rules (refused:
    ProtocolError); a read-only view on `data` itself, no copy. The msgpack decoder and the gRPC Tensor use it."""
    dtype = _parse_dtype(dtype_name)
    if type(shape) is not list or len(shape) > _MAX_NDIM or not all(type(n) is int and n >= 0 for n in shape):
        raise ProtocolError(f"array shape must be a list of at most {_MAX_NDIM} non-negative ints", "shape")
    if not isinstance(data, bytes):
        raise ProtocolError(f"array data must be bytes, got {type(data).__name__}", "data")
    count = math.prod(shape)  # exact (no int64 wrap-around for absurd shapes)
    if count * dtype.itemsize != len(data):
        raise ProtocolError(
            f"array of shape {shape} and dtype {dtype.str} needs {count * dtype.itemsize} bytes, got {len(data)}", "data"
        )
    return np.frombuffer(data, dtype=dtype).reshape(shape)


def _refuse_ext(code: int, data: bytes) -> Any:
    raise ProtocolError(f"msgpack extension type {code} is not allowed", None)


def packb(obj: Any) -> bytes:
    """Encode one frame. Arrays that are not C-contiguous are copied into C order."""
    return msgpack.packb(obj, default=_encode, use_bin_type=True)


def unpackb(data: bytes, max_bytes: int | None = DEFAULT_MAX_FRAME_BYTES,
            max_elements: int = DEFAULT_MAX_FRAME_ELEMENTS) -> Any:
    """Decode one frame; raises ProtocolError for anything but well-formed msgpack with our array encoding, and for a
    frame of more than `max_bytes` bytes or `max_elements` elements (arrays and maps, plus the items they hold)."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise ProtocolError(f"a frame must be binary msgpack, got {type(data).__name__}")
    if max_bytes is not None and len(data) > max_bytes:
        raise ProtocolError(f"frame of {len(data)} bytes exceeds the limit of {max_bytes} bytes", None, code="frame_too_large")
    budget = _Budget(max_elements)
    try:
        # max_array_len / max_map_len refuse one huge container at its header, before its item table is allocated
        obj = msgpack.unpackb(data, object_hook=budget.map, list_hook=budget.list, ext_hook=_refuse_ext, raw=False,
                              strict_map_key=False, max_array_len=max_elements, max_map_len=max_elements)
    except ProtocolError:
        raise
    except ValueError as exc:
        if "exceeds max_" in str(exc):  # msgpack's own length caps
            raise budget.refusal() from exc
        raise ProtocolError(f"malformed msgpack frame (ValueError: {str(exc) or 'invalid bytes'})") from exc
    except (msgpack.ExtraData, msgpack.FormatError, msgpack.StackError, TypeError) as exc:
        raise ProtocolError(f"malformed msgpack frame ({type(exc).__name__}: {str(exc) or 'invalid bytes'})") from exc
    _refuse_timestamps((obj,))
    return obj


class FrameBudgetError(ProtocolError):
    """A frame holds more elements than the decoder was allowed (`bad_frame`, like every broken frame)."""


class _Budget:
    """The msgpack hooks of one frame: every map and list counts 1 + its items against `max_elements`."""

    def __init__(self, max_elements: int) -> None:
        self.max_elements, self.left = max_elements, max_elements

    def refusal(self) -> ProtocolError:
        return FrameBudgetError(f"frame holds more than {self.max_elements} msgpack elements (arrays and maps, plus "
                             "their items; limit max_frame_elements): send arrays numpy-encoded")

    def _spend(self, n: int) -> None:
        self.left -= n
        if self.left < 0:
            raise self.refusal()

    def map(self, obj: dict) -> Any:
        self._spend(1 + len(obj))
        return _decode(obj)

    def list(self, items: list) -> list:
        self._spend(1 + len(items))
        _refuse_timestamps(items)
        return items


def _refuse_timestamps(items: Any) -> None:
    # msgpack decodes extension -1 (timestamp) itself, without asking ext_hook. The hooks see every map (its keys and
    # values) and list as it is built, innermost first, so checking direct items covers the frame in the one pass.
    for item in items:
        if type(item) is msgpack.Timestamp:
            _refuse_ext(-1, b"")
