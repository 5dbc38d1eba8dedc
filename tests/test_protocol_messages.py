"""Message validation: each refusal names the field and what was expected; accepted layouts parse."""

import numpy as np
import pytest

from contextflow.protocol import (
    ContextFlowError, Episode, Infer, Metadata, ProtocolError, Reset, SetDemo, ValidationError, check_protocol,
    error_text, packb, parse_error_text, parse_request, resize_with_pad, rotate_180, unpackb,
)

META = Metadata(preset="tiny", cameras=("image", "wrist_image"), image_size=(32, 32), state_dim=8, action_dim=7,
                action_horizon=50, flow_steps=10)


def img(h=32, w=32):
    return np.random.default_rng(h * w).integers(0, 255, (h, w, 3), dtype=np.uint8)


def obs(**over):
    d = {"images": {"image": img(), "wrist_image": img()}, "state": np.zeros(8, np.float32), "prompt": "go"}
    d.update(over)
    return d


def demo(T=40, **over):
    d = {"images": {c: np.zeros((T, 32, 32, 3), np.uint8) for c in META.cameras},
         "state": np.zeros((T, 8), np.float32), "actions": np.zeros((T, 7), np.float32), "prompt": "go"}
    d.update(over)
    return d


def refused(msg, code, field, text):
    with pytest.raises(ContextFlowError) as info:
        parse_request(unpackb(packb(msg)), META)
    err = info.value
    assert (err.code, err.field) == (code, field), err
    assert text in err.message, err.message
    return err


def test_plain_dict_is_infer():
    req = parse_request(obs(), META)
    assert isinstance(req, Infer) and req.observation.state.dtype == np.float32 and req.observation.prompt == "go"


def test_op_infer_set_demo_reset():
    assert isinstance(parse_request({"op": "infer", "obs": obs()}, META), Infer)
    assert isinstance(parse_request({"op": "set_demo", "demo": demo()}, META), SetDemo)
    assert isinstance(parse_request({"op": "reset"}, META), Reset)


def test_openpi_libero_layout():
    req = parse_request({"observation/image": img(256, 256), "observation/wrist_image": img(256, 256),
                         "observation/state": np.zeros(8), "prompt": "pick up the milk"}, META)
    o = req.observation
    assert set(o.images) == {"image", "wrist_image"} and o.images["image"].shape == (32, 32, 3)
    assert o.prompt == "pick up the milk"


def test_aloha_layout_channels_first():
    req = parse_request(obs(images={"image": np.zeros((3, 48, 64), np.uint8), "wrist_image": img()}), META)
    assert req.observation.images["image"].shape == (32, 32, 3)


def test_set_demo_subsamples_and_resizes():
    ep = parse_request({"op": "set_demo", "demo": demo(T=300, images={c: np.zeros((300, 3, 64, 64), np.uint8) for c in META.cameras})}, META).episode
    assert ep.images["image"].shape == (8, 32, 32, 3) and ep.state.shape == (128, 8) and ep.actions.shape == (128, 7)


def test_missing_state_named():
    refused({k: v for k, v in obs().items() if k != "state"}, "missing_field", "state", "required key missing")


def test_wrong_state_size_named():
    refused(obs(state=np.zeros(5)), "invalid_field", "state", "a vector of 8 numbers")


def test_wrong_state_dtype_named():
    refused(obs(state=np.array(["a"] * 8)), "invalid_field", "state", "a vector [8]")


def test_wrong_state_rank_named():
    refused(obs(state=np.zeros((2, 8))), "invalid_field", "state", "a vector")


def test_nan_state_refused():
    refused(obs(state=np.array([0, 0, np.nan, 0, 0, 0, 0, 0], np.float32)), "invalid_field", "state", "NaN or inf")


def test_inf_demo_action_refused():
    actions = np.zeros((40, 7), np.float32)
    actions[3, 2] = np.inf
    refused({"op": "set_demo", "demo": demo(actions=actions)}, "invalid_field", "demo.actions", "NaN or inf")


def test_unknown_camera_named():
    refused(obs(images={"image": img(), "wrist_image": img(), "right_wrist": img()}), "unknown_camera",
            "images.right_wrist", "unknown camera 'right_wrist'")


def test_missing_camera_named():
    refused(obs(images={"image": img()}), "missing_field", "images.wrist_image", "missing camera")


def test_image_dtype_named():
    refused(obs(images={"image": img().astype(np.float32), "wrist_image": img()}), "invalid_field", "images.image", "uint8")


def test_image_rank_named():
    refused(obs(images={"image": np.zeros((32, 32), np.uint8), "wrist_image": img()}), "invalid_field", "images.image", "rank-3")


def test_oversized_image_refused():
    refused(obs(images={"image": np.zeros((4096, 8, 3), np.uint8), "wrist_image": img()}), "invalid_field", "images.image", "image sides")


def test_prompt_must_be_string():
    refused(obs(prompt=5), "invalid_field", "prompt", "a string")


def test_too_long_prompt_refused():
    refused(obs(prompt="x" * 5000), "invalid_field", "prompt", "at most 1000 characters")


def test_unknown_op_named():
    refused({"op": "explode"}, "unknown_op", "op", "unknown op 'explode'")


def test_demo_state_action_length_mismatch():
    refused({"op": "set_demo", "demo": demo(actions=np.zeros((39, 7)))}, "invalid_field", "demo.actions", "as many actions as states")


def test_demo_frame_counts_must_agree():
    images = {"image": np.zeros((5, 32, 32, 3), np.uint8), "wrist_image": np.zeros((6, 32, 32, 3), np.uint8)}
    refused({"op": "set_demo", "demo": demo(images=images)}, "invalid_field", "demo.images", "same number of frames")


def test_too_many_demo_steps_refused():
    T = META.limits.max_demo_steps + 1
    refused({"op": "set_demo", "demo": demo(T=1, state=np.zeros((T, 8)), actions=np.zeros((T, 7)))},
            "invalid_field", "demo.state", "expected 4 to 10000 steps")


def test_demo_with_a_frame_per_step_or_subsampled_only():
    # 30 frames but 60 states: neither a full demo nor one subsampled to the demo_spec
    images = {c: np.zeros((30, 32, 32, 3), np.uint8) for c in META.cameras}
    refused({"op": "set_demo", "demo": demo(T=60, images=images)}, "invalid_field", "demo.images",
            "one frame per step (60 states) or a demo subsampled to the demo_spec (8 frames, 128 states")
    spec = META.demo_spec  # what a client sends after subsampling: accepted as is
    sub = demo(T=spec.states, images={c: np.zeros((spec.frames, 32, 32, 3), np.uint8) for c in META.cameras})
    assert parse_request(unpackb(packb({"op": "set_demo", "demo": sub})), META).episode.num_frames == spec.frames


def test_demo_too_short_to_show_anything_refused():
    refused({"op": "set_demo", "demo": demo(T=1)}, "invalid_field", "demo.state", "expected 4 to 10000 steps, got 1")
    assert parse_request(unpackb(packb({"op": "set_demo", "demo": demo(T=4)})), META).episode.num_steps == 128


@pytest.mark.parametrize("shape", [(40, 0, 32, 3), (40, 32, 0, 3), (40, 3, 0, 0)])
def test_demo_with_empty_frames_refused(shape):
    # zero-size frames used to reach the resize (a division by zero: an internal error, not a named refusal)
    images = {c: np.zeros(shape, np.uint8) for c in META.cameras}
    refused({"op": "set_demo", "demo": demo(images=images)}, "invalid_field", "demo.images.image",
            "image sides between 1 and 2048")


def test_demo_missing_actions_named():
    d = demo()
    del d["actions"]
    refused({"op": "set_demo", "demo": d}, "missing_field", "demo.actions", "required key missing")


def test_frame_not_a_map():
    refused([1, 2, 3], "invalid_field", "frame", "a map")


def test_bad_seed_refused():
    refused(obs(seed=-1), "invalid_field", "seed", "non-negative integer")


def test_metadata_round_trip_and_version_check():
    assert Metadata.from_dict(unpackb(packb(META.to_dict()))) == META
    d = META.to_dict()
    for key in ("protocol", "preset", "cameras", "image_size", "state_dim", "action_dim", "action_horizon",
                "flow_steps", "demo_spec", "limits"):
        assert key in d
    assert d["demo_spec"] == {"frames": 8, "states": 128, "actions": 128}
    check_protocol("contextflow/1.3")
    with pytest.raises(ProtocolError, match="incompatible") as info:
        Metadata.from_dict({**d, "protocol": "contextflow/2"})
    assert info.value.code == "incompatible_protocol"


def test_error_text_round_trip():
    err = ValidationError("expected a string, got int 5", field="prompt")
    back = parse_error_text(error_text(err))
    assert (back.code, back.field, back.message) == ("invalid_field", "prompt", "expected a string, got int 5")
    assert parse_error_text("Traceback ...").code == "internal"


def test_resize_with_pad_keeps_aspect_and_centers():
    out = resize_with_pad(np.full((20, 40, 3), 255, np.uint8), 32, 32)
    assert out.shape == (32, 32, 3)
    assert (out[:8] == 0).all() and (out[-8:] == 0).all() and (out[8:24] == 255).all()


def test_rotate_180():
    a = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)
    np.testing.assert_array_equal(rotate_180(a), a[::-1, ::-1])
    np.testing.assert_array_equal(rotate_180(rotate_180(a)), a)


def test_demo_hash_same_for_full_and_presubsampled():
    full = parse_request({"op": "set_demo", "demo": demo(T=300)}, META).episode
    pre = parse_request({"op": "set_demo", "demo": full.to_wire()}, META).episode
    assert isinstance(full, Episode) and full.content_hash() == pre.content_hash()


GOOD_PROJECTION = np.array([[40.0, 0, 16, 1], [0, 40, 16, 2], [0, 0, 1, 1.5]])  # a pinhole, rank 3


@pytest.mark.parametrize("projection,text", [
    (np.zeros((3, 4)), "all zeros"),
    (np.vstack([GOOD_PROJECTION[:2], GOOD_PROJECTION[0] - 2 * GOOD_PROJECTION[1]]), "got rank 2"),
    (np.outer([1.0, 0.5, 2.0], GOOD_PROJECTION[2]), "got rank 1"),
    (np.hstack([GOOD_PROJECTION[:, :2], GOOD_PROJECTION[:, :1], GOOD_PROJECTION[:, 3:]]), "left block of rank 2"),
    (np.full((3, 4), np.nan), "finite"),
], ids=["zeros", "rank 2", "rank 1", "no camera centre", "nan"])
def test_a_degenerate_calibration_is_refused_naming_the_camera(projection, text):
    """Finite but no pinhole camera (every localization on it divides by zero): invalid_field
    demo.calibration.<camera>, before any model work."""
    refused({"op": "set_demo", "demo": demo(calibration={"image": projection})}, "invalid_field",
            "demo.calibration.image", text)
    ok = parse_request(unpackb(packb({"op": "set_demo", "demo": demo(calibration={"image": GOOD_PROJECTION})})), META)
    assert ok.episode.calibration["image"].shape == (3, 4)
