"""The real openpi-client package reads our frames and we read its frames."""

import numpy as np
import pytest

from contextflow.protocol import packb, unpackb

openpi_codec = pytest.importorskip("openpi_client.msgpack_numpy")

MESSAGES = [
    np.arange(24, dtype=np.float32).reshape(2, 3, 4),
    {"observation/image": np.random.default_rng(0).integers(0, 255, (224, 224, 3), dtype=np.uint8),
     "observation/state": np.zeros(8, np.float64), "prompt": "pick up the milk"},
    {"actions": np.ones((50, 7), np.float32), "server_timing": {"infer_ms": 3.5}},
    np.float32(2.5),
    np.int64(7),
]


@pytest.mark.parametrize("msg", MESSAGES, ids=["array", "libero_obs", "reply", "f32", "i64"])
def test_bytes_identical_to_openpi(msg):
    assert packb(msg) == openpi_codec.packb(msg)


@pytest.mark.parametrize("msg", MESSAGES, ids=["array", "libero_obs", "reply", "f32", "i64"])
def test_each_side_decodes_the_other(msg):
    ours, theirs = unpackb(openpi_codec.packb(msg)), openpi_codec.unpackb(packb(msg))
    for out in (ours, theirs):
        if isinstance(msg, dict):
            for key, value in msg.items():
                if isinstance(value, np.ndarray):
                    np.testing.assert_array_equal(out[key], value)
                    assert out[key].dtype == value.dtype
        else:
            np.testing.assert_array_equal(out, msg)
