"""Demo subsampling: 8 frames, 128 states and actions, uniform with first and last, repeat-padded."""

import numpy as np
import pytest

from contextflow.protocol import DemoSpec, Episode, frame_indices, sequence_indices, subsample_episode


def episode(T: int, cams=("image", "wrist_image"), side=8) -> Episode:
    rng = np.random.default_rng(T)
    return Episode(
        images={c: rng.integers(0, 255, (T, side, side, 3), dtype=np.uint8) for c in cams},
        state=np.arange(T, dtype=np.float32)[:, None].repeat(8, 1),
        actions=np.arange(T, dtype=np.float32)[:, None].repeat(7, 1) + 0.5,
        prompt="put the bowl on the plate",
    )


@pytest.mark.parametrize("T", [1, 2, 7, 8, 9, 127, 128, 129, 800])
def test_indices_include_first_and_last_and_are_sorted(T):
    for idx, n in ((frame_indices(T, 8), 8), (sequence_indices(T, 128), 128)):
        assert len(idx) == n and idx[0] == 0 and idx[-1] == T - 1
        assert (np.diff(idx) >= 0).all()


def test_single_step_episode_repeats_its_only_step():
    demo = subsample_episode(episode(1))
    assert demo.images["image"].shape == (8, 8, 8, 3) and demo.state.shape == (128, 8)
    assert (demo.state == 0).all() and (demo.actions == 0.5).all()


def test_short_episode_keeps_every_state_and_repeats_the_last():
    demo = subsample_episode(episode(50))
    np.testing.assert_array_equal(demo.state[:50, 0], np.arange(50))
    assert (demo.state[50:, 0] == 49).all()


def test_long_episode_is_spread_uniformly():
    demo = subsample_episode(episode(800))
    frames = frame_indices(800, 8)
    np.testing.assert_array_equal(frames, [0, 114, 228, 342, 456, 570, 684, 799])
    steps = demo.state[:, 0]
    assert steps[0] == 0 and steps[-1] == 799 and len(np.unique(steps)) == 128
    assert np.abs(np.diff(steps) - 799 / 127).max() < 1.0


def test_three_cameras_share_frame_indices():
    ep = episode(300, cams=("top", "left_wrist", "right_wrist"))
    demo = subsample_episode(ep)
    idx = frame_indices(300, 8)
    for cam in ep.images:
        np.testing.assert_array_equal(demo.images[cam], ep.images[cam][idx])


@pytest.mark.parametrize("T", [1, 5, 128, 800])
def test_subsampling_is_idempotent(T):
    once = subsample_episode(episode(T))
    twice = subsample_episode(once)
    assert once.content_hash() == twice.content_hash()


def test_custom_spec():
    demo = subsample_episode(episode(100), DemoSpec(frames=4, states=16, actions=32))
    assert demo.num_frames == 4 and demo.state.shape == (16, 8) and demo.actions.shape == (32, 7)


def test_episode_save_load_round_trip(tmp_path):
    ep = episode(20)
    ep.save(tmp_path / "demo.npz")
    back = Episode.load(tmp_path / "demo.npz")
    assert back.content_hash() == ep.content_hash() and back.prompt == ep.prompt


def test_episode_load_refuses_pickled_objects(tmp_path):
    np.savez(tmp_path / "evil.npz", state=np.array([object()], dtype=object), actions=np.zeros((1, 7)))
    with pytest.raises(ValueError, match="evil.npz"):
        Episode.load(tmp_path / "evil.npz")


def test_episode_load_names_missing_keys(tmp_path):
    np.savez(tmp_path / "partial.npz", state=np.zeros((3, 8)))
    with pytest.raises(ValueError, match="lacks \\['actions'\\]"):
        Episode.load(tmp_path / "partial.npz")


def test_cameras_must_agree_on_frame_count():
    with pytest.raises(ValueError, match="same number of frames"):
        Episode(images={"a": np.zeros((3, 4, 4, 3), np.uint8), "b": np.zeros((4, 4, 4, 3), np.uint8)},
                state=np.zeros((3, 8)), actions=np.zeros((3, 7)))
