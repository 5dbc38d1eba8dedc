"""contextflow-collect and the LeRobotDataset v3.0 writer: the files, their layout, and that the one reader
(contextflow.datasets, which contextflow-train uses) reads them."""

from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from contextflow.datasets import LAYOUTS, LeRobotWriter, open_dataset, read_episodes
from contextflow.datasets.lerobot_writer import decode_png
from contextflow.protocol import Episode
from contextflow.sim_clients import collect as collect_mod
from contextflow.sim_clients.sims import SIMS, SimSpec
from sim_fixtures import FakeEnv, FakeExpert, needs_libero

V3_FILES = ("meta/info.json", "meta/tasks.parquet", "meta/stats.json", "meta/episodes/chunk-000/file-000.parquet",
            "data/chunk-000/file-000.parquet")


def make_episode(t: int, prompt: str, seed: int, size=(24, 32)) -> Episode:
    rng = np.random.default_rng(seed)
    return Episode(images={c: rng.integers(0, 255, (t, *size, 3), dtype=np.uint8) for c in ("image", "wrist_image")},
                   state=rng.normal(size=(t, 8)), actions=rng.uniform(-1, 1, (t, 7)), prompt=prompt)


def check_v3_layout(root, episodes: int, frames: int, tasks: list[str], size) -> None:
    for rel in V3_FILES:
        assert (root / rel).is_file(), rel
        if rel.endswith(".parquet"):
            pq.read_metadata(root / rel)  # a real parquet file
    info = json.loads((root / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 10
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (episodes, frames, len(tasks))
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    feats = info["features"]
    assert feats["image"]["dtype"] == feats["wrist_image"]["dtype"] == "image"
    assert feats["image"]["shape"] == [*size, 3] and feats["state"]["shape"] == [8] and feats["actions"]["shape"] == [7]
    for key in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        assert key in feats
    schema = pq.read_schema(root / "data/chunk-000/file-000.parquet")
    assert str(schema.field("image").type) == "struct<bytes: binary, path: string>"
    assert str(schema.field("state").type).startswith("fixed_size_list<element: float>[8]")
    data = pq.read_table(root / "data/chunk-000/file-000.parquet")
    assert data.num_rows == frames and data.column("index").to_pylist() == list(range(frames))
    png = data.column("image")[0].as_py()["bytes"]
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and decode_png(png).shape == (*size, 3)
    eps = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [e["episode_index"] for e in eps] == list(range(episodes))
    assert eps[-1]["dataset_to_index"] == frames and all(e["length"] > 0 for e in eps)
    task_rows = pq.read_table(root / "meta/tasks.parquet").to_pylist()
    assert [r["__index_level_0__"] for r in task_rows] == tasks
    stats = json.loads((root / "meta/stats.json").read_text())
    assert np.array(stats["image"]["mean"]).shape == (3, 1, 1) and len(stats["state"]["std"]) == 8


def test_writer_writes_lerobot_v3_that_reads_back(tmp_path):
    eps = [make_episode(5, "task a", 0), make_episode(7, "task b", 1), make_episode(4, "task a", 2)]
    with LeRobotWriter(tmp_path / "ds", fps=10) as w:
        for ep in eps:
            w.add_episode(ep)
    check_v3_layout(tmp_path / "ds", 3, 16, ["task a", "task b"], (24, 32))
    back = list(read_episodes(tmp_path / "ds"))
    for a, b in zip(eps, back):
        np.testing.assert_array_equal(a.images["wrist_image"], b.images["wrist_image"])
        np.testing.assert_array_equal(a.state, b.state)
        np.testing.assert_array_equal(a.actions, b.actions)
        assert a.prompt == b.prompt
    assert len(list(read_episodes(tmp_path / "ds", task="TASK A"))) == 2
    with pytest.raises(FileExistsError):
        LeRobotWriter(tmp_path / "ds", fps=10)


def test_lerobot_layout_uses_lerobot_s_own_names_and_train_reads_it(tmp_path):
    ep = Episode(images={"top": np.full((6, 16, 16, 3), 90, np.uint8)}, state=np.ones((6, 14)),
                 actions=np.zeros((6, 14)), prompt="transfer the cube")
    with LeRobotWriter(tmp_path / "ds", fps=50, cameras=("top",), **LAYOUTS["lerobot"]) as w:
        w.add_episode(ep)
    feats = json.loads((tmp_path / "ds/meta/info.json").read_text())["features"]
    assert {"observation.images.top", "observation.state", "action"} <= set(feats)
    back = open_dataset(tmp_path / "ds").episode(0)
    assert back.images["top"].shape == (6, 16, 16, 3) and back.state.shape == (6, 14)
    (mine,) = read_episodes(tmp_path / "ds")
    np.testing.assert_array_equal(mine.images["top"], ep.images["top"])


def test_writer_refuses_mismatched_episodes(tmp_path):
    w = LeRobotWriter(tmp_path / "ds", fps=10)
    w.add_episode(make_episode(3, "a", 0))
    with pytest.raises(ValueError, match="shapes"):
        w.add_episode(make_episode(3, "a", 1, size=(16, 16)))
    bad = make_episode(3, "a", 2)
    del bad.images["wrist_image"]
    with pytest.raises(ValueError, match="lacks cameras"):
        w.add_episode(bad)


def test_failed_episodes_are_dropped_and_counted(tmp_path, monkeypatch):
    fake = SimSpec("fake", fps=10, control_hz=20, robot_type="fake", layout="libero", suites=("s",),
                   default_suite="s",
                   list_tasks=lambda s: ["0"], resolve_task=lambda s, t: "0",
                   make_env=lambda *a, **k: FakeEnv(), make_expert=lambda env: FakeExpert(fail_on={1}))
    monkeypatch.setitem(SIMS, "fake", fake)
    summary = collect_mod.collect("fake", None, None, 3, tmp_path / "ds", npz_dir=tmp_path / "npz", progress=False,
                                  log=lambda *_: None)
    assert (summary["kept"], summary["failed"]) == (2, 1)
    assert len(list((tmp_path / "npz").glob("*.npz"))) == 2
    filled = collect_mod.collect("fake", None, None, 3, tmp_path / "ds2", fill=True, progress=False,
                                 log=lambda *_: None)
    assert (filled["kept"], filled["failed"]) == (3, 1)
    assert json.loads((tmp_path / "ds2/meta/info.json").read_text())["total_episodes"] == 3


@needs_libero
def test_a_real_scenes_unfinished_episodes_are_dropped_and_counted(tmp_path, monkeypatch):
    """The real LIBERO scene and expert, episodes cut at 6 steps (the expert needs ~100): the scene's own success
    predicate says failed, so nothing is written and both are counted, with their steps."""
    import dataclasses

    real = SIMS["libero"]
    seen = []

    def short_env(*args, **kwargs):
        env = real.make_env(*args, **kwargs)
        env.max_steps = 6
        seen.append(env)
        return env

    monkeypatch.setitem(SIMS, "libero", dataclasses.replace(real, make_env=short_env))
    summary = collect_mod.collect("libero", "libero_object", ["alphabet soup"], 2, tmp_path / "ds",
                                  npz_dir=tmp_path / "npz", image_size=(32, 32), render_size=64, fast_render=True,
                                  progress=False, log=lambda *_: None)
    assert (summary["kept"], summary["failed"], summary["steps"]) == (0, 2, 12), summary
    assert type(seen[0]).__name__ == "LiberoEnv" and not seen[0].success()
    assert list((tmp_path / "npz").glob("*.npz")) == [] and not (tmp_path / "ds/meta/info.json").exists()


def test_two_tasks_with_one_prompt_are_refused(tmp_path, monkeypatch):
    """A dataset keys tasks by prompt: two tasks that share one would train as one task."""
    prompts = {"0": "put the bowl away", "1": "stack the cups", "2": "put the bowl away"}
    fake = SimSpec("fake", fps=10, control_hz=20, robot_type="fake", layout="libero", suites=("s",),
                   default_suite="s", list_tasks=lambda s: list(prompts), resolve_task=lambda s, t: t,
                   make_env=lambda suite, task, *a, **k: FakeEnv(prompt=prompts[task]),
                   make_expert=lambda env: FakeExpert())
    monkeypatch.setitem(SIMS, "fake", fake)
    assert collect_mod.collect("fake", None, ["0", "1"], 1, tmp_path / "ok", progress=False,
                               log=lambda *_: None)["kept"] == 2
    with pytest.raises(ValueError, match="tasks 0 and 2 share the prompt 'put the bowl away'"):
        collect_mod.collect("fake", None, ["0", "1", "2"], 1, tmp_path / "clash", progress=False, log=lambda *_: None)


def check_libero_labels(root, info) -> None:
    """--labels: the target's position relative to the hand goes to ~0 where the expert closes the gripper on it,
    and every camera's role mask shows the target."""
    from contextflow.sim_clients.libero import SEG_ROLES, SEG_TARGET

    feats = info["features"]
    assert feats["label.target_pos"] == {"dtype": "float32", "shape": [3], "names": None}
    assert feats["label.seg.image"]["shape"] == feats["label.seg.wrist_image"]["shape"] == [32, 32]
    data = pq.read_table(root / "data/chunk-000/file-000.parquet")
    target = np.array(data.column("label.target_pos").to_pylist())
    close = int(np.argmax(np.array(data.column("actions").to_pylist())[:, -1] > 0))  # the expert's first close
    assert close > 0 and np.linalg.norm(target[close]) < 0.05 < np.linalg.norm(target[0])
    for cam in ("image", "wrist_image"):
        seg = np.array(data.column(f"label.seg.{cam}").to_pylist(), dtype=np.uint8).reshape(-1, 32, 32)
        assert seg.max() < len(SEG_ROLES) and (seg[close] == SEG_TARGET).sum() > 0


@needs_libero
@pytest.mark.slow
@pytest.mark.timeout(600)  # one LIBERO episode rendered with labels: ~40 s alone, several minutes on a busy machine
def test_collect_cli_writes_a_libero_dataset_train_reads(tmp_path):
    out, npz = tmp_path / "libero_object", tmp_path / "demos"
    rc = collect_mod.main(["--sim", "libero", "--suite", "libero_object", "--tasks", "alphabet soup",
                           "--episodes", "1", "--out", str(out), "--npz", str(npz), "--image-size", "32",
                           "--render-size", "64", "--fast-render", "--labels", "--no-progress"])
    assert rc == 0
    info = json.loads((out / "meta/info.json").read_text())
    check_v3_layout(out, 1, info["total_frames"], ["pick up the alphabet soup and place it in the basket"], (32, 32))
    check_libero_labels(out, info)
    summary = json.loads((out / "meta/collect.json").read_text())
    assert summary["kept"] == 1 and summary["steps_per_second"] > 0
    demo = Episode.load(next(npz.glob("*.npz")))
    assert demo.images["image"].shape[1:] == (32, 32, 3) and demo.num_steps == info["total_frames"]

    reader = open_dataset(out)
    assert reader.cameras == ("image", "wrist_image")
    ep = reader.episode(0)
    np.testing.assert_array_equal(ep.images["image"], demo.images["image"])
    np.testing.assert_allclose(ep.state, demo.state)
    np.testing.assert_allclose(ep.actions, demo.actions)
    assert ep.prompt == demo.prompt


@needs_libero
@pytest.mark.slow
@pytest.mark.timeout(600)
def test_relabel_adds_the_labels_a_labelled_collection_has(tmp_path):
    """A dataset collected without --labels gets them by replaying its episodes; a wrong start index is refused."""
    from contextflow.sim_clients.relabel import ReplayMismatch, relabel

    out = tmp_path / "plain"
    assert collect_mod.main(["--sim", "libero", "--suite", "libero_object", "--tasks", "1", "--episodes", "1",
                             "--start-index", "3", "--out", str(out), "--image-size", "32", "--render-size", "64",
                             "--fast-render", "--no-progress"]) == 0
    with pytest.raises(ReplayMismatch, match="does not reproduce"):
        relabel(out, tmp_path / "wrong", start_index=4, progress=False)
    info = relabel(out, tmp_path / "labelled", start_index=3, progress=False)
    check_libero_labels(tmp_path / "labelled", info)
    before, after = open_dataset(out).episode(0), open_dataset(tmp_path / "labelled").episode(0)
    np.testing.assert_array_equal(before.images["image"], after.images["image"])
    np.testing.assert_array_equal(before.state, after.state)
