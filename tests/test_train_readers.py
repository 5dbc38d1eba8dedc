"""Dataset readers: LeRobot v2.1 / v3.0 (PNG in parquet, mp4 video) and LIBERO hdf5, written here and read back;
feature maps; clear errors naming the file at fault."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from contextflow.datasets import DatasetError, EpisodeStore, open_dataset
from contextflow.protocol import Episode, resize_with_pad
from train_fixtures import LEROBOT_NAMES, make_episode, make_episodes, write_lerobot, write_libero_hdf5

pytest.importorskip("pyarrow")
pytest.importorskip("av")


@pytest.fixture(scope="module")
def episodes():
    return make_episodes(tasks=3, per_task=2, length=10)


def _check_same(reader, episodes, video: bool):
    assert len(reader.episodes) == len(episodes)
    for i, src in enumerate(episodes):
        info = reader.episodes[i]
        assert info.task == src.task and info.length == src.length
        ep = reader.episode(i)
        assert isinstance(ep, Episode) and ep.prompt == src.task
        np.testing.assert_array_equal(ep.state, src.state)
        np.testing.assert_array_equal(ep.actions, src.actions)
        for cam, frames in ep.images.items():
            want = src.images["image" if cam in ("image", "front") else "wrist_image"]
            assert frames.shape == want.shape and frames.dtype == np.uint8
            err = np.abs(frames.astype(int) - want.astype(int)).mean()
            assert err < (8.0 if video else 1e-9), (cam, err)


@pytest.mark.parametrize("version", ["v2.1", "v3.0"])
def test_lerobot_png_in_parquet_reads_back(tmp_path, episodes, version):
    root = write_lerobot(tmp_path / "ds", episodes, version=version, fixed_lists=version == "v3.0")
    reader = open_dataset(root)
    assert reader.version == version and reader.cameras == ("image", "wrist_image")
    assert reader.features.name == "libero"  # the public LIBERO set's names are picked up by `auto`
    _check_same(reader, episodes, video=False)


def test_lerobot_v3_av1_video_all_episodes_in_one_mp4(tmp_path, episodes):
    av = pytest.importorskip("av")
    try:
        av.codec.Codec("libsvtav1", "w")
    except Exception:
        pytest.skip("no AV1 encoder in this PyAV build")
    root = write_lerobot(tmp_path / "ds", episodes, version="v3.0", video=True, codec="libsvtav1",
                         episodes_per_file=4)
    assert len(list((root / "videos").rglob("*.mp4"))) == 2  # one file per camera
    _check_same(open_dataset(root), episodes, video=True)


def test_lerobot_v21_h264_video_per_episode(tmp_path, episodes):
    root = write_lerobot(tmp_path / "ds", episodes, version="v2.1", video=True, codec="h264")
    _check_same(open_dataset(root), episodes, video=True)


def test_lerobot_names_preset_and_camera_order(tmp_path, episodes):
    root = write_lerobot(tmp_path / "ds", episodes, version="v3.0", names=LEROBOT_NAMES)
    reader = open_dataset(root)
    assert reader.features.name == "lerobot"
    assert reader.cameras == ("front", "wrist")
    _check_same(reader, episodes, video=False)
    explicit = open_dataset(root, {"cameras": {"wrist_image": "observation.images.wrist"},
                                   "state": "observation.state", "actions": ["action"]})
    assert explicit.cameras == ("wrist_image",)


def test_libero_hdf5_reads_back_turned_upright(tmp_path, episodes):
    for t in range(3):
        write_libero_hdf5(tmp_path / "suite" / f"KITCHEN_SCENE{t}_task_number_{t}_demo.hdf5",
                          [e for e in episodes if e.task == f"task number {t}"])
    reader = open_dataset(tmp_path / "suite")
    assert reader.features.name == "libero_hdf5" and reader.cameras == ("image", "wrist_image")
    _check_same(reader, episodes, video=False)  # stored upside down, read upright
    one = open_dataset(tmp_path / "suite" / "KITCHEN_SCENE1_task_number_1_demo.hdf5")
    assert [e.episode_index for e in one.episodes] == [0, 1]


def test_libero_hdf5_language_from_file_name_without_problem_info(tmp_path):
    write_libero_hdf5(tmp_path / "LIVING_ROOM_SCENE2_put_the_bowl_on_the_plate_demo.hdf5",
                      [make_episode(0, 0, 6)], problem_info=False)
    reader = open_dataset(tmp_path / "LIVING_ROOM_SCENE2_put_the_bowl_on_the_plate_demo.hdf5")
    assert reader.episodes[0].task == "put the bowl on the plate"


def test_images_resized_to_model_size_and_only_demo_frames_decoded(tmp_path, episodes):
    root = write_lerobot(tmp_path / "ds", episodes, version="v3.0")
    reader = open_dataset(root)
    store = EpisodeStore(reader, (32, 32))
    ep = store.episode(1)
    assert ep.images["image"].shape == (episodes[1].length, 32, 32, 3)
    np.testing.assert_array_equal(ep.images["image"][3], resize_with_pad(episodes[1].images["image"][3], 32, 32))
    partial = reader.episode(1, (32, 32), frames=np.array([0, 0, 4, 9]))
    np.testing.assert_array_equal(partial.images["wrist_image"], ep.images["wrist_image"][[0, 0, 4, 9]])
    assert partial.num_steps == episodes[1].length


# ---- errors: a missing or malformed file is named ----------------------------------------------------------

@pytest.fixture()
def v3(tmp_path, episodes):
    return write_lerobot(tmp_path / "ds", episodes[:2], version="v3.0", episodes_per_file=1)


def _raises_naming(path_part: str, fn):
    with pytest.raises(DatasetError) as info:
        fn()
    assert path_part in str(info.value), str(info.value)
    return info.value


def test_missing_path_and_missing_info(tmp_path, v3):
    _raises_naming("nowhere", lambda: open_dataset(tmp_path / "nowhere"))
    (v3 / "meta" / "info.json").unlink()
    err = _raises_naming("info.json", lambda: open_dataset(v3))
    assert "missing" in err.problem


def test_malformed_info_json(v3):
    (v3 / "meta" / "info.json").write_text("{not json")
    _raises_naming("info.json", lambda: open_dataset(v3))
    (v3 / "meta" / "info.json").write_text(json.dumps({"codebase_version": "v1.6", "fps": 10}))
    err = _raises_naming("info.json", lambda: open_dataset(v3))
    assert "codebase_version" in err.problem


def test_feature_map_naming_absent_keys(v3):
    err = _raises_naming("info.json", lambda: open_dataset(v3, "lerobot"))
    assert "observation.images" in err.problem and "image" in err.problem


def test_missing_and_corrupt_data_parquet(v3):
    reader = open_dataset(v3)
    (v3 / "data" / "chunk-000" / "file-001.parquet").write_bytes(b"PAR1 not really")
    _raises_naming("file-001.parquet", lambda: reader.episode(1))
    (v3 / "data" / "chunk-000" / "file-000.parquet").unlink()
    err = _raises_naming("file-000.parquet", lambda: reader.low_dim(0))
    assert "missing" in err.problem


def test_missing_episode_metadata_v3(v3):
    shutil.rmtree(v3 / "meta" / "episodes")
    _raises_naming("meta/episodes", lambda: open_dataset(v3))


def test_malformed_episodes_jsonl_v21(tmp_path, episodes):
    root = write_lerobot(tmp_path / "v2", episodes[:2], version="v2.1")
    with open(root / "meta" / "episodes.jsonl", "a") as f:
        f.write("{broken\n")
    err = _raises_naming("episodes.jsonl", lambda: open_dataset(root))
    assert "line 3" in err.problem


def test_missing_video_file(tmp_path, episodes):
    root = write_lerobot(tmp_path / "vid", episodes[:2], version="v2.1", video=True, codec="h264")
    reader = open_dataset(root)
    victim = root / "videos" / "chunk-000" / "wrist_image" / "episode_000001.mp4"
    victim.unlink()
    _raises_naming("episode_000001.mp4", lambda: reader.episode(1))
    victim.write_bytes(b"\x00" * 100)
    _raises_naming("episode_000001.mp4", lambda: reader.episode(1))


def test_bad_hdf5_files(tmp_path):
    bad = tmp_path / "bad.hdf5"
    bad.write_bytes(b"this is no hdf5")
    _raises_naming("bad.hdf5", lambda: open_dataset(bad))
    import h5py

    with h5py.File(tmp_path / "empty.hdf5", "w") as f:
        f.create_group("other")
    err = _raises_naming("empty.hdf5", lambda: open_dataset(tmp_path / "empty.hdf5"))
    assert "'data'" in err.problem


def test_not_a_dataset_folder(tmp_path):
    (tmp_path / "x").mkdir()
    _raises_naming("x", lambda: open_dataset(tmp_path / "x"))


def test_several_datasets_read_as_one(tmp_path, episodes):
    """`--data A B`: one reader over both, episodes in order; parts that disagree are refused by name."""
    a = write_lerobot(tmp_path / "a", episodes[:4])
    b = write_lerobot(tmp_path / "b", episodes[4:], version="v2.1", fixed_lists=False)
    reader = open_dataset([a, b])
    assert reader.paths == [str(a), str(b)]
    _check_same(reader, episodes, video=False)
    assert [e.index for e in reader.episodes] == list(range(len(episodes)))
    assert reader.tasks == list(dict.fromkeys(e.task for e in episodes))
    wide = [make_episode(9, 0, 10, state_dim=9)]
    c = write_lerobot(tmp_path / "c", wide)
    with pytest.raises(DatasetError, match=r"state/action widths 9/7 differ"):
        open_dataset([a, c])
