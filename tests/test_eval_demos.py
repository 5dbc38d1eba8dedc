"""`contextflow-eval --demo-from` reads every layout contextflow-train reads, through the one reader
(contextflow.datasets): LeRobot v2.1 / v3.0 with PNG or video cameras, this project's writer output, LIBERO hdf5 and
Episode .npz folders; a folder it cannot read is a one-line error naming the path and what was expected."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from contextflow.datasets import DatasetError, LeRobotWriter, task_key
from contextflow.protocol import Episode
from contextflow.sim_clients import evaluate as eval_mod
from contextflow.sim_clients.sims import SIMS, SimSpec
from sim_fixtures import FakeEnv, FakeExpert
from train_fixtures import LEROBOT_NAMES, make_episodes, write_lerobot, write_libero_hdf5

pytest.importorskip("pyarrow")
pytest.importorskip("av")


@pytest.fixture(scope="module")
def episodes():
    return make_episodes(tasks=2, per_task=2, length=8, size=(32, 32))


def _check_demos(demos, episodes, video: bool, cameras=("image", "wrist_image")) -> None:
    assert sorted(demos) == sorted({task_key(e.task) for e in episodes})
    for task in demos:
        want = [e for e in episodes if task_key(e.task) == task]
        assert len(demos[task]) == len(want)
        for got, src in zip(demos[task], want):
            assert isinstance(got, Episode) and got.prompt == src.task
            np.testing.assert_array_equal(got.state, src.state)
            np.testing.assert_array_equal(got.actions, src.actions)
            assert tuple(got.images) == cameras
            for cam, frames in got.images.items():
                ref = src.images["image" if cam in ("image", "front") else "wrist_image"]
                assert frames.shape == ref.shape and frames.dtype == np.uint8
                err = np.abs(frames.astype(int) - ref.astype(int)).mean()
                assert err < (8.0 if video else 1e-9), (task, cam, err)


def test_lerobot_v21_video_dataset(tmp_path, episodes):
    # the layout that used to fail with FileNotFoundError: .../meta/episodes/chunk-000/file-000.parquet
    root = write_lerobot(tmp_path / "ds", episodes, version="v2.1", video=True, codec="h264")
    _check_demos(eval_mod.load_demos(root), episodes, video=True)


@pytest.mark.parametrize("version,video", [("v3.0", True), ("v3.0", False), ("v2.1", False)])
def test_lerobot_v30_and_png_datasets(tmp_path, episodes, version, video):
    root = write_lerobot(tmp_path / "ds", episodes, version=version, video=video, codec="h264",
                         episodes_per_file=3, fixed_lists=version == "v3.0")
    _check_demos(eval_mod.load_demos(root), episodes, video=video)


def test_lerobot_s_own_column_names(tmp_path, episodes):
    root = write_lerobot(tmp_path / "ds", episodes, version="v3.0", names=LEROBOT_NAMES)
    _check_demos(eval_mod.load_demos(root), episodes, video=False, cameras=("front", "wrist"))


@pytest.mark.parametrize("video", [False, True])
def test_this_project_s_writer_output(tmp_path, episodes, video):
    with LeRobotWriter(tmp_path / "ds", fps=10, video=video) as w:
        for e in episodes:
            w.add_episode(Episode(images=e.images, state=e.state, actions=e.actions, prompt=e.task))
    _check_demos(eval_mod.load_demos(tmp_path / "ds"), episodes, video=video)


def test_libero_hdf5_suite(tmp_path, episodes):
    for t in (0, 1):
        write_libero_hdf5(tmp_path / "suite" / f"KITCHEN_SCENE1_task_{t}_demo.hdf5", episodes[2 * t : 2 * t + 2])
    _check_demos(eval_mod.load_demos(tmp_path / "suite"), episodes, video=False)  # turned back upright


def test_npz_folder_and_file(tmp_path, episodes):
    for k, e in enumerate(episodes):
        Episode(images=e.images, state=e.state, actions=e.actions, prompt=e.task).save(tmp_path / f"d{k}.npz")
    _check_demos(eval_mod.load_demos(tmp_path), episodes, video=False)
    one = eval_mod.load_demos(tmp_path / "d0.npz")
    assert list(one) == [task_key(episodes[0].task)] and len(one[task_key(episodes[0].task)]) == 1


def test_frames_are_decoded_only_when_a_demo_is_used(tmp_path, episodes):
    root = write_lerobot(tmp_path / "ds", episodes, version="v2.1", video=True, codec="h264")
    demos = eval_mod.load_demos(root)
    shutil.rmtree(root / "videos")  # listing tasks needed no video
    with pytest.raises(DatasetError, match="episode_000000.mp4"):
        demos[task_key(episodes[0].task)][0]


def _raises_naming(path_part: str, source) -> str:
    with pytest.raises(DatasetError) as info:
        eval_mod.load_demos(source)
    assert path_part in str(info.value), str(info.value)
    return str(info.value)


def test_unreadable_sources_name_the_path_and_what_was_expected(tmp_path, episodes):
    (tmp_path / "empty").mkdir()
    msg = _raises_naming(str(tmp_path / "empty"), tmp_path / "empty")
    assert "expected a folder of Episode .npz files" in msg and "LeRobot" in msg and "hdf5" in msg
    _raises_naming("nowhere", tmp_path / "nowhere")
    (tmp_path / "notes.txt").write_text("hello")
    assert "not a dataset" in _raises_naming("notes.txt", tmp_path / "notes.txt")
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    assert "Episode .npz" in _raises_naming("bad.npz", tmp_path / "bad.npz")
    broken = write_lerobot(tmp_path / "v21", episodes, version="v2.1")
    (broken / "meta" / "episodes.jsonl").unlink()
    assert "LeRobot v2 episode list" in _raises_naming("episodes.jsonl", broken)
    info = json.loads((broken / "meta" / "info.json").read_text())
    (broken / "meta" / "info.json").write_text(json.dumps({**info, "codebase_version": "v1.6"}))
    assert "expected v2.x or v3.0" in _raises_naming("info.json", broken)


def test_cli_prints_the_error_without_a_traceback(tmp_path, monkeypatch, capsys):
    fake = SimSpec("fake", fps=10, control_hz=20, robot_type="fake", layout="libero", suites=("s",),
                   default_suite="s", list_tasks=lambda s: ["0"], resolve_task=lambda s, t: "0",
                   make_env=lambda *a, **k: FakeEnv(), make_expert=lambda env: FakeExpert())
    monkeypatch.setitem(SIMS, "fake", fake)
    (tmp_path / "empty").mkdir()
    rc = eval_mod.main(["--server", "ws://127.0.0.1:9", "--sim", "fake", "--trials", "1", "--no-progress",
                        "--demo-from", str(tmp_path / "empty"), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith(f"contextflow-eval: {tmp_path / 'empty'}: not a dataset: expected")
    assert "Traceback" not in err
