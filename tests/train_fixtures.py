"""Writers of small, real datasets for the training tests: LeRobot v2.1 and v3.0 (PNG in parquet, or mp4 video
with PyAV) and LIBERO hdf5 (h5py). They follow the on-disk layouts LeRobot and LIBERO write, so the readers are
tested against the formats, not against themselves."""

from __future__ import annotations

import io
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

LIBERO_NAMES = {"cameras": {"image": "image", "wrist_image": "wrist_image"}, "state": "state", "actions": "actions"}
LEROBOT_NAMES = {"cameras": {"front": "observation.images.front", "wrist": "observation.images.wrist"},
                 "state": "observation.state", "actions": "action"}


@dataclass
class FakeEpisode:
    task: str
    images: dict[str, np.ndarray]  # {camera: uint8 [T, H, W, 3]}, cameras named "image" and "wrist_image"
    state: np.ndarray  # f32 [T, Ds]
    actions: np.ndarray  # f32 [T, Da]

    @property
    def length(self) -> int:
        return len(self.state)


def make_episode(task_id: int, seed: int, length: int, size: tuple[int, int] = (48, 64), task: str | None = None,
                 state_dim: int = 8, action_dim: int = 7) -> FakeEpisode:
    """A smooth, task-dependent episode: a bright square moves over a task-colored background; actions steer a
    state that drifts toward a per-task goal (so a policy conditioned on the demo can learn something)."""
    rng = np.random.default_rng([task_id, seed])
    h, w = size
    t = np.arange(length)
    images = {}
    for c, cam in enumerate(("image", "wrist_image")):
        frames = np.zeros((length, h, w, 3), np.uint8)
        frames[..., 0] = 40 + 50 * (task_id % 4)
        frames[..., 1] = 30 + 40 * c
        frames[..., 2] = 90
        for k in range(length):
            y = int((h - 12) * k / max(length - 1, 1))
            x = int((w - 12) * ((k * (1 + c) + seed * 3) % length) / max(length - 1, 1))
            frames[k, y : y + 12, x : x + 12] = (230, 220, 200)
        images[cam] = frames
    goal = np.linspace(-1, 1, action_dim) * (1 + task_id) / 4
    actions = (goal[None, :] * np.cos(t / 7.0)[:, None] + 0.05 * rng.standard_normal((length, action_dim)))
    state = np.zeros((length, state_dim))
    state[:, :action_dim] = np.cumsum(actions, 0) * 0.1 + rng.standard_normal(action_dim) * 0.1
    state[:, action_dim:] = np.sin(t / 5.0)[:, None]
    return FakeEpisode(task or f"task number {task_id}", images, state.astype(np.float32),
                       actions.astype(np.float32))


def make_episodes(tasks: int = 3, per_task: int = 2, length: int = 12, size=(48, 64), lengths=None) -> list[FakeEpisode]:
    out = []
    for ti in range(tasks):
        for k in range(per_task):
            n = lengths[len(out)] if lengths is not None else length + 2 * k
            out.append(make_episode(ti, k, n, size))
    return out


def _png(img: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG")
    return buf.getvalue()


def encode_video(path: Path, frames: np.ndarray, fps: int, codec: str) -> None:
    import av

    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as container:
        stream = container.add_stream(codec, rate=fps)
        stream.height, stream.width = frames.shape[1], frames.shape[2]
        stream.pix_fmt = "yuv420p"
        for img in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def _vector_array(x: np.ndarray, fixed: bool):
    import pyarrow as pa

    flat = pa.array(x.reshape(-1).astype(np.float32), type=pa.float32())
    if fixed:
        return pa.FixedSizeListArray.from_arrays(flat, x.shape[1])
    offsets = pa.array(np.arange(0, x.size + 1, x.shape[1], dtype=np.int32))
    return pa.ListArray.from_arrays(offsets, flat)


def _frames_table(eps: list[FakeEpisode], first_ep: int, first_index: int, names: dict, task_index: dict,
                  fps: int, video: bool, fixed_lists: bool):
    import pyarrow as pa

    cols: dict[str, object] = {}
    if not video:
        for cam, key in names["cameras"].items():
            src = "image" if cam in ("image", "front") else "wrist_image"
            structs = [{"bytes": _png(img), "path": f"frame_{k:06d}.png"} for ep in eps for k, img in
                       enumerate(ep.images[src])]
            cols[key] = pa.array(structs, type=pa.struct([("bytes", pa.binary()), ("path", pa.string())]))
    cols[names["state"]] = _vector_array(np.concatenate([e.state for e in eps]), fixed_lists)
    cols[names["actions"]] = _vector_array(np.concatenate([e.actions for e in eps]), fixed_lists)
    n = sum(e.length for e in eps)
    cols["timestamp"] = pa.array(np.concatenate([np.arange(e.length) / fps for e in eps]).astype(np.float32))
    cols["frame_index"] = pa.array(np.concatenate([np.arange(e.length) for e in eps]).astype(np.int64))
    cols["episode_index"] = pa.array(np.concatenate([np.full(e.length, first_ep + i) for i, e in enumerate(eps)])
                                     .astype(np.int64))
    cols["index"] = pa.array(np.arange(first_index, first_index + n, dtype=np.int64))
    cols["task_index"] = pa.array(np.concatenate([np.full(e.length, task_index[e.task]) for e in eps])
                                  .astype(np.int64))
    return pa.table(cols)


def _info(version: str, eps: list[FakeEpisode], names: dict, fps: int, video: bool, codec: str) -> dict:
    e0 = eps[0]
    feats = {}
    for cam, key in names["cameras"].items():
        src = "image" if cam in ("image", "front") else "wrist_image"
        h, w = e0.images[src].shape[1:3]
        ft = {"dtype": "video" if video else "image", "shape": [h, w, 3], "names": ["height", "width", "channels"]}
        if video:
            ft["info"] = {"video.height": h, "video.width": w, "video.codec": codec, "video.pix_fmt": "yuv420p",
                          "video.is_depth_map": False, "video.fps": fps, "video.channels": 3, "has_audio": False}
        feats[key] = ft
    feats[names["state"]] = {"dtype": "float32", "shape": [e0.state.shape[1]], "names": None}
    feats[names["actions"]] = {"dtype": "float32", "shape": [e0.actions.shape[1]], "names": None}
    for k, dt in (("timestamp", "float32"), ("frame_index", "int64"), ("episode_index", "int64"),
                  ("index", "int64"), ("task_index", "int64")):
        feats[k] = {"dtype": dt, "shape": [1], "names": None}
    info = {"codebase_version": version, "robot_type": "panda", "total_episodes": len(eps),
            "total_frames": sum(e.length for e in eps), "total_tasks": len({e.task for e in eps}),
            "chunks_size": 1000, "fps": fps, "splits": {"train": f"0:{len(eps)}"}, "features": feats}
    if version.startswith("v2"):
        info.update(total_chunks=1, total_videos=len(eps) * len(names["cameras"]) if video else 0,
                    data_path="data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
                    video_path="videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
                    if video else None)
    else:
        info.update(data_files_size_in_mb=100, video_files_size_in_mb=500,
                    data_path="data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
                    video_path="videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
                    if video else None)
    return info


def write_lerobot(root: Path, eps: list[FakeEpisode], version: str = "v3.0", video: bool = False,
                  codec: str = "libsvtav1", fps: int = 10, names: dict = LIBERO_NAMES,
                  episodes_per_file: int = 4, fixed_lists: bool = True) -> Path:
    """A LeRobot dataset at `root`: v2.1 (a file per episode) or v3.0 (`episodes_per_file` per data file, all of a
    camera's episodes in one mp4)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    root = Path(root)
    (root / "meta").mkdir(parents=True, exist_ok=True)
    tasks = list(dict.fromkeys(e.task for e in eps))
    task_index = {t: i for i, t in enumerate(tasks)}
    (root / "meta" / "info.json").write_text(json.dumps(_info(version, eps, names, fps, video, codec), indent=4))
    if version.startswith("v2"):
        with open(root / "meta" / "tasks.jsonl", "w") as f:
            for t, i in task_index.items():
                f.write(json.dumps({"task_index": i, "task": t}) + "\n")
        with open(root / "meta" / "episodes.jsonl", "w") as f:
            for i, e in enumerate(eps):
                f.write(json.dumps({"episode_index": i, "tasks": [e.task], "length": e.length}) + "\n")
        with open(root / "meta" / "episodes_stats.jsonl", "w") as f:
            for i, e in enumerate(eps):
                f.write(json.dumps({"episode_index": i, "stats": {names["state"]: {
                    "mean": e.state.mean(0).tolist(), "std": e.state.std(0).tolist()}}}) + "\n")
        index = 0
        for i, e in enumerate(eps):
            path = root / f"data/chunk-000/episode_{i:06d}.parquet"
            path.parent.mkdir(parents=True, exist_ok=True)
            pq.write_table(_frames_table([e], i, index, names, task_index, fps, video, fixed_lists), path)
            index += e.length
            if video:
                for cam, key in names["cameras"].items():
                    src = "image" if cam in ("image", "front") else "wrist_image"
                    encode_video(root / f"videos/chunk-000/{key}/episode_{i:06d}.mp4", e.images[src], fps, codec)
        return root
    # v3.0: tasks.parquet as pandas writes a frame indexed by task (the index becomes a column)
    pq.write_table(pa.table({"task_index": pa.array(list(task_index.values()), pa.int64()),
                             "__index_level_0__": pa.array(tasks)}), root / "meta" / "tasks.parquet")
    rows: dict[str, list] = {k: [] for k in ("episode_index", "tasks", "length", "data/chunk_index",
                                             "data/file_index", "dataset_from_index", "dataset_to_index")}
    index = 0
    for fi in range(0, len(eps), episodes_per_file):
        group = eps[fi : fi + episodes_per_file]
        path = root / f"data/chunk-000/file-{fi // episodes_per_file:03d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(_frames_table(group, fi, index, names, task_index, fps, video, fixed_lists), path,
                       row_group_size=7)
        for k, e in enumerate(group):
            rows["episode_index"].append(fi + k)
            rows["tasks"].append([e.task])
            rows["length"].append(e.length)
            rows["data/chunk_index"].append(0)
            rows["data/file_index"].append(fi // episodes_per_file)
            rows["dataset_from_index"].append(index)
            rows["dataset_to_index"].append(index + e.length)
            index += e.length
    if video:  # one mp4 per camera holding every episode back to back
        for cam, key in names["cameras"].items():
            src = "image" if cam in ("image", "front") else "wrist_image"
            encode_video(root / f"videos/{key}/chunk-000/file-000.mp4",
                         np.concatenate([e.images[src] for e in eps]), fps, codec)
            starts = np.concatenate([[0], np.cumsum([e.length for e in eps])[:-1]]) / fps
            rows[f"videos/{key}/chunk_index"] = [0] * len(eps)
            rows[f"videos/{key}/file_index"] = [0] * len(eps)
            rows[f"videos/{key}/from_timestamp"] = starts.tolist()
            rows[f"videos/{key}/to_timestamp"] = (starts + np.array([e.length for e in eps]) / fps).tolist()
    rows["meta/episodes/chunk_index"] = [0] * len(eps)
    rows["meta/episodes/file_index"] = [0] * len(eps)
    rows[f"stats/{names['state']}/mean"] = [e.state.mean(0).tolist() for e in eps]
    path = root / "meta/episodes/chunk-000/file-000.parquet"
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.table(rows), path)
    stats = {names["state"]: {"mean": np.concatenate([e.state for e in eps]).mean(0).tolist()}}
    (root / "meta" / "stats.json").write_text(json.dumps(stats))
    return root


def write_libero_hdf5(path: Path, eps: list[FakeEpisode], problem_info: bool = True) -> Path:
    """One LIBERO task file: data/demo_N/{actions, obs/{agentview_rgb, eye_in_hand_rgb, ee_pos, ee_ori,
    gripper_states, joint_states}}, with the task in data.attrs['problem_info']. Images are stored upside down,
    as LIBERO renders them."""
    import h5py

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        if problem_info:
            data.attrs["problem_info"] = json.dumps({"problem_name": "libero_tabletop_manipulation",
                                                     "domain_name": "robosuite",
                                                     "language_instruction": eps[0].task})
        data.attrs["env_args"] = json.dumps({"env_name": "Libero_Tabletop_Manipulation"})
        for i, e in enumerate(eps):
            g = data.create_group(f"demo_{i}")
            g.create_dataset("actions", data=e.actions.astype(np.float64))
            g.create_dataset("rewards", data=np.zeros(e.length, np.uint8))
            obs = g.create_group("obs")
            obs.create_dataset("agentview_rgb", data=e.images["image"][:, ::-1, ::-1])
            obs.create_dataset("eye_in_hand_rgb", data=e.images["wrist_image"][:, ::-1, ::-1])
            obs.create_dataset("ee_pos", data=e.state[:, :3].astype(np.float64))
            obs.create_dataset("ee_ori", data=e.state[:, 3:6].astype(np.float64))
            obs.create_dataset("gripper_states", data=e.state[:, 6:8].astype(np.float64))
            obs.create_dataset("joint_states", data=np.zeros((e.length, 7)))
            g.attrs["num_samples"] = e.length
    return path
