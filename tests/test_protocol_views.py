"""Where a server localizes on larger images than its model reads (sampling `localize_image_size`, PROTOCOL §5.2):
the demo keeps its calibrated cameras' frames at that size (views), the client sends those and an episode's first
observation at it, and nothing changes where the server does not ask for it."""

from __future__ import annotations

import numpy as np
import pytest

from contextflow.client.wire import infer_message
from contextflow.protocol import Metadata, make_set_demo, packb, parse_episode, parse_observation, unpackb

CAMERAS, SIDE, RAW = ("top", "wrist"), 32, 256


def meta(sampling: dict | None) -> Metadata:
    extra = {} if sampling is None else {"sampling": sampling}
    return Metadata(preset="tiny", cameras=CAMERAS, image_size=(SIDE, SIDE), state_dim=8, action_dim=7,
                    action_horizon=50, flow_steps=10, extra=extra)


FINE = meta({"retarget": "localize", "localize_image_size": [128, 128]})


def pinhole(side: int) -> np.ndarray:
    """A camera 1 m above the table looking down, for a `side` px image."""
    f = side / 2
    return np.array([[f, 0, side / 2, 0], [0, -f, side / 2, 0], [0, 0, -1, 1.0]])


def raw_demo(steps: int = 20) -> dict:
    rng = np.random.default_rng(3)
    return {"images": {cam: rng.integers(0, 256, (steps, RAW, RAW, 3), dtype=np.uint8) for cam in CAMERAS},
            "state": rng.normal(size=(steps, 8)).astype(np.float32),
            "actions": rng.normal(size=(steps, 7)).astype(np.float32), "prompt": "go",
            "calibration": {"top": pinhole(RAW)}}


@pytest.mark.parametrize("sampling", [None, {"retarget": "off", "localize_image_size": [128, 128]},
                                      {"retarget": "localize", "localize_image_size": [SIDE, SIDE]},
                                      {"retarget": "localize", "localize_image_size": None}])
def test_no_views_where_the_server_localizes_on_the_models_images(sampling):
    m = meta(sampling)
    assert m.localize_size is None
    ep = parse_episode(raw_demo(), m)
    assert ep.views == {} and ep.view_calibration == {}
    assert ep.to_wire(views=True)["images"]["top"].shape[1:3] == (SIDE, SIDE)
    o = parse_observation({"images": {c: np.zeros((RAW, RAW, 3), np.uint8) for c in CAMERAS},
                           "state": np.zeros(8, np.float32)}, m)
    assert o.sent == {}


def test_a_demo_keeps_its_calibrated_cameras_view_and_is_one_demo_full_size_or_as_sent():
    raw = raw_demo()
    ep = parse_episode(raw, FINE)
    assert FINE.localize_size == (128, 128)
    assert set(ep.views) == {"top"} and ep.views["top"].shape == (8, 128, 128, 3)  # only the calibrated camera
    assert ep.images["top"].shape[1:3] == (SIDE, SIDE)
    point = np.array([0.1, -0.05, 0.0, 1.0])  # one table point: the same place in the view and the model's image
    uv_view = (ep.view_calibration["top"] @ point)[:2] / (ep.view_calibration["top"] @ point)[2]
    uv_model = (ep.calibration["top"] @ point)[:2] / (ep.calibration["top"] @ point)[2]
    np.testing.assert_allclose(uv_view, uv_model * 128 / SIDE, atol=1e-9)
    # what a client sends: the calibrated camera as its view; the server's parse of it is the same demo
    sent = unpackb(packb(make_set_demo(ep)))["demo"]
    assert sent["images"]["top"].shape[1:3] == (128, 128) and sent["images"]["wrist"].shape[1:3] == (SIDE, SIDE)
    again = parse_episode(sent, FINE)
    assert again.content_hash() == ep.content_hash()
    np.testing.assert_array_equal(again.views["top"], ep.views["top"])
    np.testing.assert_array_equal(again.images["top"], ep.images["top"])
    # the view is part of the demo: another view, another cache entry
    other = parse_episode({**raw, "calibration": {"top": pinhole(RAW) * [[1], [1], [1.01]]}}, FINE)
    assert other.content_hash() != ep.content_hash()


def test_the_client_sends_an_episodes_first_observation_at_the_localizers_size_and_the_rest_at_the_models():
    obs = {"images": {c: np.full((RAW, RAW, 3), 7, np.uint8) for c in CAMERAS}, "state": np.zeros(8, np.float32)}
    first = infer_message({**obs, "episode_start": True}, FINE, localize=True)
    later = infer_message(obs, FINE)
    assert {c: v.shape for c, v in first["images"].items()} == {c: (128, 128, 3) for c in CAMERAS}
    assert {c: v.shape for c, v in later["images"].items()} == {c: (SIDE, SIDE, 3) for c in CAMERAS}
    parsed = parse_observation(unpackb(packb(first)), FINE)  # the server: the model's size, and the image as sent
    assert parsed.images["top"].shape == (SIDE, SIDE, 3) and parsed.view("top", (128, 128)).shape == (128, 128, 3)
    plain = infer_message(obs, meta(None), localize=True)  # a server that did not ask: the model's size
    assert plain["images"]["top"].shape == (SIDE, SIDE, 3)


def test_sampling_json_names_a_bad_localize_image_size():
    from contextflow.model.sampling import SamplingConfig

    assert SamplingConfig().updated({"localize_image_size": [96, 128]}).localize_image_size == (96, 128)
    for bad in ([0, 128], [128], "128", [128.0, 128], [4096, 4096]):
        with pytest.raises(ValueError, match=r"localize_image_size: expected \[height, width\]"):
            SamplingConfig().updated({"localize_image_size": bad})
