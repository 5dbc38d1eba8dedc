"""A LeRobotDataset v3.0 writer (images as PNG in parquet, or as mp4 video), the layout LeRobot 0.4-0.6 writes.

    root/meta/info.json                           codebase_version "v3.0", fps, features, path templates
    root/meta/tasks.parquet                       task_index per task string (the task is the pandas index)
    root/meta/episodes/chunk-000/file-000.parquet episode_index, tasks, length, data/{chunk,file}_index,
                                                  dataset_{from,to}_index, meta/episodes/*, stats/<feature>/<stat>
    root/meta/stats.json                          per feature: min, max, mean, std, count
    root/data/chunk-000/file-000.parquet          one row per frame, many episodes per file (rolled at ~100 MB)
    root/videos/<camera>/chunk-000/file-000.mp4   with `video=True`: each camera's episodes back to back

Frame columns: every camera as `struct<bytes: binary, path: string>` holding PNG bytes, vectors as
`fixed_size_list<float32>[n]`, extra per-frame arrays (`add_episode(..., extras=)`: simulator labels such as object
positions, float32, or segmentation, uint8 [H, W]) flattened as `fixed_size_list` of their dtype with their shape
in info.json (readers that do not ask for them never read them), and `timestamp` (float32), `frame_index`, `episode_index`, `index`, `task_index`
(int64). Image stats are per channel over pixels scaled to [0, 1] (shape [3, 1, 1]), as LeRobot computes them.
Video is H.264 in 4:4:4 at CRF 15 (`VIDEO`): on the 64x64 LIBERO set a frame takes ~200 bytes (agent view) to
~700 (wrist) instead of PNG's ~7.8 kB, off by 1-1.7/255 on average (4:2:0, LeRobot's default, halves the colour
resolution of images this small); any LeRobot reader decodes it. Episodes start at `from_timestamp` = frames
before / fps, as LeRobot writes them.

What this writes is read back by the one reader of the box (`open_dataset`, `read_episodes`), as any LeRobot
dataset is.
"""

from __future__ import annotations

import io
import json
import shutil
from pathlib import Path

import numpy as np

from ..protocol import Episode
from .features import LEROBOT_IMAGE_PREFIX

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000  # files per chunk folder
DATA_FILE_MB = 100
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
# Column names: the public LIBERO LeRobot set's, or LeRobot's own (its ALOHA sets: observation.images.top, ...).
LAYOUTS = {"libero": {"image_prefix": "", "state_key": "state", "actions_key": "actions"},
           "lerobot": {"image_prefix": LEROBOT_IMAGE_PREFIX, "state_key": "observation.state",
                       "actions_key": "action"}}
VIDEO = {"codec": "libx264", "pix_fmt": "yuv444p", "options": {"crf": "15", "g": "40"}}  # g: keyframes for seeks
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
INDEX_FEATURES = {"timestamp": "float32", "frame_index": "int64", "episode_index": "int64", "index": "int64",
                  "task_index": "int64"}


def encode_png(img: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(img)).save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


def decode_png(data: bytes) -> np.ndarray:
    from PIL import Image

    with Image.open(io.BytesIO(data)) as im:
        return np.asarray(im.convert("RGB"))


class _Stats:
    """Running min/max/mean/std of one feature: vectors per dimension, images per channel over pixels in [0, 1]
    (every 4th pixel each way). `count` reports frames, as LeRobot does."""

    def __init__(self, image: bool):
        self.image = image
        self.n = 0
        self.sum = self.sumsq = self.min = self.max = None

    def add(self, x: np.ndarray) -> None:
        x = np.asarray(x, dtype=np.float64)
        x = x[:, ::4, ::4, :].reshape(-1, x.shape[-1]) / 255.0 if self.image else x.reshape(len(x), -1)
        s, ss, lo, hi = x.sum(0), (x * x).sum(0), x.min(0), x.max(0)
        if self.sum is None:
            self.sum, self.sumsq, self.min, self.max = s, ss, lo, hi
        else:
            self.sum, self.sumsq = self.sum + s, self.sumsq + ss
            self.min, self.max = np.minimum(self.min, lo), np.maximum(self.max, hi)
        self.n += len(x)

    def to_dict(self, frames: int) -> dict[str, list]:
        mean = self.sum / self.n
        std = np.sqrt(np.maximum(self.sumsq / self.n - mean * mean, 0.0))
        out = {"min": self.min, "max": self.max, "mean": mean, "std": std}
        if self.image:
            out = {k: v.reshape(-1, 1, 1) for k, v in out.items()}
        return {**{k: v.tolist() for k, v in out.items()}, "count": [int(frames)]}


class LeRobotWriter:
    """Append episodes (protocol `Episode`s: images per camera, state, actions, prompt), then `close()`.

    Column names: camera `c` is `image_prefix + c`, then `state_key` and `actions_key`; the defaults are the public
    LIBERO LeRobot set's names (`image`, `wrist_image`, `state`, `actions`); `**LAYOUTS["lerobot"]` gives LeRobot's
    own (`observation.images.<cam>`, `observation.state`, `action`).
    """

    def __init__(self, root: str | Path, fps: int, cameras: tuple[str, ...] = ("image", "wrist_image"),
                 state_key: str = "state", actions_key: str = "actions", image_prefix: str = "",
                 robot_type: str | None = None,
                 overwrite: bool = False, data_file_mb: int = DATA_FILE_MB, video: bool = False,
                 names: dict[str, list[str]] | None = None):
        import pyarrow as pa

        self.pa = pa
        self.root = Path(root)
        if self.root.exists() and any(self.root.iterdir()):
            if not overwrite:
                raise FileExistsError(f"{self.root} exists and is not empty (pass overwrite=True / --overwrite)")
            shutil.rmtree(self.root)
        (self.root / "meta").mkdir(parents=True, exist_ok=True)
        self.fps, self.cameras, self.robot_type = int(fps), tuple(cameras), robot_type
        self.state_key, self.actions_key = state_key, actions_key
        # per-dim names of the state and action columns (info.json "names"); a column not named gets [its key]
        self.names = {k: list(v) for k, v in (names or {}).items() if v}
        self.columns = {cam: image_prefix + cam for cam in self.cameras}  # camera -> its column
        self.data_file_bytes = data_file_mb * 1024 * 1024
        self.tasks: dict[str, int] = {}
        self.episodes: list[dict] = []
        self.shapes: dict[str, list[int]] = {}
        self.stats: dict[str, _Stats] = {}
        self.extra_dtypes: dict[str, str] = {}  # extras' keys -> dtype name, from the first episode
        self.total_frames = 0
        self._writer = None
        self._file_index = -1
        self._file_bytes = 0
        self._closed = False
        self.video = video
        self._videos: dict[str, tuple] = {}  # camera -> (av container, stream), opened at the first episode
        self._video_frames = 0  # frames already in each camera's video

    # --- writing ----------------------------------------------------------------------------------------------
    def add_episode(self, episode: Episode, task: str | None = None,
                    extras: dict[str, np.ndarray] | None = None) -> int:
        """Write one episode; returns its episode_index. `extras`: more per-frame columns, {key: [T, ...] float32
        or uint8}, the same keys and shapes in every episode."""
        pa = self.pa
        task = task if task is not None else episode.prompt
        n = episode.num_steps
        if n == 0:
            raise ValueError("cannot write an empty episode")
        missing = [c for c in self.cameras if c not in episode.images]
        if missing:
            raise ValueError(f"episode lacks cameras {missing} (has {sorted(episode.images)})")
        for cam in self.cameras:
            if len(episode.images[cam]) != n:
                raise ValueError(f"camera {cam}: {len(episode.images[cam])} frames for {n} steps")
        extras = {k: np.ascontiguousarray(v) for k, v in (extras or {}).items()}
        for key, arr in extras.items():
            if len(arr) != n or arr.dtype not in (np.float32, np.uint8):
                raise ValueError(f"extras[{key!r}]: expected float32 or uint8 [{n}, ...], got {arr.dtype} "
                                 f"{list(arr.shape)}")
        shapes = {**{self.columns[c]: list(episode.images[c].shape[1:]) for c in self.cameras},
                  self.state_key: [episode.state.shape[1]], self.actions_key: [episode.actions.shape[1]],
                  **{k: list(v.shape[1:]) for k, v in extras.items()}}
        if not self.shapes:
            for key, names in self.names.items():
                if key in shapes and len(names) != shapes[key][0]:
                    raise ValueError(f"names[{key!r}]: {len(names)} names for {shapes[key][0]} dims")
            self.shapes = shapes
            self.extra_dtypes = {k: v.dtype.name for k, v in extras.items()}
            images = set(self.columns.values())
            self.stats = {k: _Stats(image=k in images) for k in (*shapes, *INDEX_FEATURES)
                          if self.extra_dtypes.get(k) != "uint8"}  # no mean/std of class ids
        elif shapes != self.shapes:
            raise ValueError(f"episode shapes {shapes} differ from the dataset's {self.shapes}")
        ep_index = len(self.episodes)
        task_index = self.tasks.setdefault(task, len(self.tasks))
        start = self.total_frames

        columns: dict[str, object] = {}
        struct = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
        nbytes = 0
        video_rows: dict[str, object] = {}
        for cam in self.cameras:
            if self.video:
                video_rows.update(self._append_video(cam, episode.images[cam]))
                continue
            pngs = [encode_png(img) for img in episode.images[cam]]
            nbytes += sum(map(len, pngs))
            paths = [f"{cam}/episode_{ep_index:06d}/frame_{k:06d}.png" for k in range(n)]
            columns[self.columns[cam]] = pa.array([{"bytes": b, "path": p} for b, p in zip(pngs, paths)], type=struct)
        self._video_frames += n if self.video else 0
        for key, arr in ((self.state_key, episode.state), (self.actions_key, episode.actions)):
            arr = np.ascontiguousarray(arr, dtype=np.float32)
            columns[key] = pa.FixedSizeListArray.from_arrays(pa.array(arr.reshape(-1)), arr.shape[1])
            nbytes += arr.nbytes
        for key, arr in extras.items():
            flat = arr.reshape(n, -1)
            columns[key] = pa.FixedSizeListArray.from_arrays(pa.array(flat.reshape(-1)), flat.shape[1])
            nbytes += arr.nbytes
        index_cols = {
            "timestamp": (np.arange(n) / self.fps).astype(np.float32),
            "frame_index": np.arange(n, dtype=np.int64),
            "episode_index": np.full(n, ep_index, dtype=np.int64),
            "index": np.arange(start, start + n, dtype=np.int64),
            "task_index": np.full(n, task_index, dtype=np.int64),
        }
        columns.update({k: pa.array(v) for k, v in index_cols.items()})
        table = pa.table(columns)

        if self._writer is None or self._file_bytes >= self.data_file_bytes:
            self._open_data_file(table.schema)
        self._writer.write_table(table)
        self._file_bytes += nbytes

        ep_stats = {}
        float_extras = [(k, v) for k, v in extras.items() if k in self.stats]
        for key, values in ((self.state_key, episode.state), (self.actions_key, episode.actions), *float_extras,
                            *index_cols.items()):
            s = _Stats(image=False)
            s.add(values)
            self.stats[key].add(values)
            ep_stats[key] = s.to_dict(n)
        for cam in self.cameras:
            s = _Stats(image=True)
            s.add(episode.images[cam])
            self.stats[self.columns[cam]].add(episode.images[cam])
            ep_stats[self.columns[cam]] = s.to_dict(n)
        chunk, file = divmod(self._file_index, CHUNKS_SIZE)
        self.episodes.append({"episode_index": ep_index, "tasks": [task], "length": n, "data/chunk_index": chunk,
                              "data/file_index": file, "dataset_from_index": start, "dataset_to_index": start + n,
                              **video_rows, "stats": ep_stats})
        self.total_frames += n
        return ep_index

    def _append_video(self, cam: str, frames: np.ndarray) -> dict[str, object]:
        """Encode one episode's frames onto the camera's video; -> its episode-metadata columns."""
        import av

        key = self.columns[cam]
        if cam not in self._videos:
            path = self.root / VIDEO_PATH.format(video_key=key, chunk_index=0, file_index=0)
            path.parent.mkdir(parents=True, exist_ok=True)
            container = av.open(str(path), "w")
            stream = container.add_stream(VIDEO["codec"], rate=self.fps)
            stream.height, stream.width = frames.shape[1:3]
            stream.pix_fmt, stream.options = VIDEO["pix_fmt"], dict(VIDEO["options"])
            self._videos[cam] = (container, stream)
        container, stream = self._videos[cam]
        for img in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")):
                container.mux(packet)
        start = self._video_frames / self.fps
        return {f"videos/{key}/chunk_index": 0, f"videos/{key}/file_index": 0,
                f"videos/{key}/from_timestamp": start, f"videos/{key}/to_timestamp": start + len(frames) / self.fps}

    def _close_videos(self) -> None:
        for container, stream in self._videos.values():
            for packet in stream.encode():
                container.mux(packet)
            container.close()
        self._videos = {}

    def _open_data_file(self, schema) -> None:
        import pyarrow.parquet as pq

        if self._writer is not None:
            self._writer.close()
        self._file_index += 1
        self._file_bytes = 0
        chunk, file = divmod(self._file_index, CHUNKS_SIZE)
        path = self.root / DATA_PATH.format(chunk_index=chunk, file_index=file)
        path.parent.mkdir(parents=True, exist_ok=True)
        schema = schema.with_metadata({"huggingface": json.dumps({"info": {"features": self._hf_features()}})})
        self._writer = pq.ParquetWriter(path, schema, compression="zstd")  # label masks: ~3x smaller than snappy

    # --- metadata ---------------------------------------------------------------------------------------------
    def features(self) -> dict[str, dict]:
        feats: dict[str, dict] = {}
        for col in self.columns.values():
            feats[col] = {"dtype": "video" if self.video else "image", "shape": self.shapes[col],
                          "names": ["height", "width", "channel"]}
            if self.video:
                h, w = self.shapes[col][:2]
                feats[col]["info"] = {"video.height": h, "video.width": w, "video.codec": "h264",
                                      "video.pix_fmt": VIDEO["pix_fmt"], "video.is_depth_map": False,
                                      "video.fps": self.fps, "video.channels": 3, "has_audio": False}
        for key in (self.state_key, self.actions_key):
            feats[key] = {"dtype": "float32", "shape": self.shapes[key], "names": self.names.get(key) or [key]}
        for key, dtype in self.extra_dtypes.items():
            feats[key] = {"dtype": dtype, "shape": self.shapes[key], "names": None}
        for key, dtype in INDEX_FEATURES.items():
            feats[key] = {"dtype": dtype, "shape": [1], "names": None}
        return feats

    def _hf_features(self) -> dict:
        out: dict[str, dict] = {} if self.video else {col: {"_type": "Image"} for col in self.columns.values()}
        for key in (self.state_key, self.actions_key):
            out[key] = {"feature": {"dtype": "float32", "_type": "Value"}, "length": self.shapes[key][0],
                        "_type": "Sequence"}
        for key, dtype in self.extra_dtypes.items():
            out[key] = {"feature": {"dtype": dtype, "_type": "Value"}, "length": int(np.prod(self.shapes[key])),
                        "_type": "Sequence"}
        out.update({k: {"dtype": v, "_type": "Value"} for k, v in INDEX_FEATURES.items()})
        return out

    def close(self) -> dict:
        """Write the metadata files; returns info.json's content. Idempotent."""
        import pyarrow.parquet as pq

        pa = self.pa
        if self._closed:
            return json.loads((self.root / "meta" / "info.json").read_text())
        if not self.episodes:
            raise ValueError(f"{self.root}: no episode was written")
        if self._writer is not None:
            self._writer.close()
        self._close_videos()
        self._closed = True
        n_eps = len(self.episodes)
        info = {
            "codebase_version": CODEBASE_VERSION, "robot_type": self.robot_type, "total_episodes": n_eps,
            "total_frames": self.total_frames, "total_tasks": len(self.tasks), "chunks_size": CHUNKS_SIZE,
            "data_files_size_in_mb": self.data_file_bytes // (1024 * 1024), "video_files_size_in_mb": 500,
            "fps": self.fps, "splits": {"train": f"0:{n_eps}"}, "data_path": DATA_PATH,
            "video_path": VIDEO_PATH if self.video else None,
            "features": self.features(),
        }
        (self.root / "meta" / "info.json").write_text(json.dumps(info, indent=4))

        # tasks.parquet as pandas writes DataFrame({"task_index": ...}, index=tasks): the index is a column
        tasks = list(self.tasks)
        pandas_meta = {"index_columns": ["__index_level_0__"], "column_indexes": [], "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
             "metadata": None},
            {"name": None, "field_name": "__index_level_0__", "pandas_type": "unicode", "numpy_type": "object",
             "metadata": None}], "creator": {"library": "pyarrow", "version": pa.__version__},
            "pandas_version": "2.2.3"}
        table = pa.table({"task_index": pa.array([self.tasks[t] for t in tasks], pa.int64()),
                          "__index_level_0__": pa.array(tasks, pa.string())})
        pq.write_table(table.replace_schema_metadata({"pandas": json.dumps(pandas_meta)}),
                       self.root / "meta" / "tasks.parquet")

        rows: dict[str, list] = {}
        for ep in self.episodes:
            flat = {k: v for k, v in ep.items() if k != "stats"}
            flat.update({"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0})
            for key, st in ep["stats"].items():
                for name, value in st.items():
                    flat[f"stats/{key}/{name}"] = value
            for k, v in flat.items():
                rows.setdefault(k, []).append(v)
        path = self.root / EPISODES_PATH.format(chunk_index=0, file_index=0)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table(rows), path)

        stats = {key: s.to_dict(self.total_frames) for key, s in self.stats.items()}
        (self.root / "meta" / "stats.json").write_text(json.dumps(stats, indent=2))
        return info

    def __enter__(self) -> "LeRobotWriter":
        return self

    def __exit__(self, exc_type, *_) -> None:
        if exc_type is None and self.episodes:
            self.close()
        else:
            if self._writer is not None:
                self._writer.close()
            self._close_videos()


def _columns(info: dict) -> tuple[dict[str, str], str, str]:
    """-> ({camera: image column}, state column, actions column) of a PNG dataset's info.json."""
    columns = [k for k, f in info["features"].items() if f["dtype"] == "image"]
    vectors = [k for k, f in info["features"].items() if f["dtype"] == "float32" and k not in INDEX_FEATURES]
    state_key = next((k for k in ("state", "observation.state") if k in vectors), vectors[0])
    actions_key = next((k for k in ("actions", "action") if k in vectors), vectors[-1])
    return {k.removeprefix(LEROBOT_IMAGE_PREFIX): k for k in columns}, state_key, actions_key


def _progress(items, enabled: bool, desc: str):
    """`items` with a tqdm bar when asked for and tqdm is installed (it is optional here)."""
    if enabled:
        try:
            from tqdm import tqdm
        except ImportError:
            return items
        return tqdm(items, desc=desc, unit="ep")
    return items


def reencode_as_video(src: str | Path, dst: str | Path, overwrite: bool = False, progress: bool = True) -> dict:
    """A PNG dataset this writer wrote -> the same episodes with every camera as video (column names, fps and
    robot type kept; meta/collect.json copied, so how it was collected stays with it). Returns the new info."""
    from .features import FeatureMap
    from .lerobot import LeRobotReader, dim_names

    src, dst = Path(src), Path(dst)
    info = json.loads((src / "meta" / "info.json").read_text())
    cameras, state_key, actions_key = _columns(info)
    reader = LeRobotReader(src, FeatureMap(tuple(cameras.items()), (state_key,), (actions_key,), name="source"))
    prefix = LEROBOT_IMAGE_PREFIX if all(c.startswith(LEROBOT_IMAGE_PREFIX) for c in cameras.values()) else ""
    writer = LeRobotWriter(dst, fps=info["fps"], cameras=tuple(cameras),
                           state_key=state_key, actions_key=actions_key, image_prefix=prefix,
                           robot_type=info.get("robot_type"), overwrite=overwrite, video=True,
                           names={k: dim_names(info["features"][k]) for k in (state_key, actions_key)})
    with writer:
        for i in _progress(range(len(reader.episodes)), progress, f"encode {src.name}"):
            writer.add_episode(reader.episode(i))
    if (src / "meta" / "collect.json").exists():
        shutil.copyfile(src / "meta" / "collect.json", dst / "meta" / "collect.json")
    return writer.close()


def add_frame_columns(src: str | Path, dst: str | Path, columns: dict[int, dict[str, np.ndarray]],
                      overwrite: bool = False) -> dict:
    """A copy of a v3.0 dataset this writer wrote with more per-frame columns (e.g. simulator labels recorded by
    replaying its episodes): `columns` {episode_index: {key: [length, ...] float32 or uint8}}, the same keys and
    shapes for every episode. Frames, videos and the rest of the metadata are copied unchanged. -> the new info."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    src, dst = Path(src), Path(dst)
    if dst.exists() and any(dst.iterdir()):
        if not overwrite:
            raise FileExistsError(f"{dst} exists and is not empty (pass overwrite=True / --overwrite)")
        shutil.rmtree(dst)
    info = json.loads((src / "meta" / "info.json").read_text())
    if not str(info.get("codebase_version", "")).startswith("v3"):
        raise ValueError(f"{src}: add_frame_columns writes v3.0 datasets, got {info.get('codebase_version')!r}")
    missing = sorted(set(range(info["total_episodes"])) - set(columns))
    if missing:
        raise ValueError(f"columns: no values for episodes {missing[:5]} of {src}")
    first = columns[min(columns)]
    shutil.copytree(src, dst)
    for path in sorted((dst / "data").rglob("*.parquet")):
        table = pq.read_table(path)
        eps = table.column("episode_index").to_numpy()
        frames = table.column("frame_index").to_numpy()
        for key, like in first.items():
            rows = np.stack([columns[int(e)][key][int(f)] for e, f in zip(eps, frames)]).astype(like.dtype)
            flat = rows.reshape(len(rows), -1)
            table = table.append_column(key, pa.FixedSizeListArray.from_arrays(pa.array(flat.reshape(-1)),
                                                                               flat.shape[1]))
        hf = json.loads(table.schema.metadata[b"huggingface"]) if table.schema.metadata else {"info": {"features": {}}}
        for key, like in first.items():
            hf["info"]["features"][key] = {"feature": {"dtype": like.dtype.name, "_type": "Value"},
                                           "length": int(np.prod(like.shape[1:])), "_type": "Sequence"}
        table = table.replace_schema_metadata({**(table.schema.metadata or {}), b"huggingface": json.dumps(hf)})
        write_episode_row_groups(table, path)
    for key, like in first.items():
        info["features"][key] = {"dtype": like.dtype.name, "shape": list(like.shape[1:]), "names": None}
    (dst / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    return info


def write_episode_row_groups(table, path: str | Path) -> None:
    """Write a frames table (rows grouped by episode, as every v3.0 file is) with one parquet row group per
    episode, as LeRobotWriter does: a reader's episode filter then decodes that episode's rows alone instead of the
    whole file's, label masks included (docs/history/2026-12-17-head-weights-cues-variety.md has what that cost)."""
    import pyarrow.parquet as pq

    eps = table.column("episode_index").to_numpy()
    starts = np.flatnonzero(np.r_[True, eps[1:] != eps[:-1]])
    if len(set(eps[starts].tolist())) != len(starts):
        raise ValueError(f"{path}: an episode's rows are not contiguous")
    with pq.ParquetWriter(path, table.schema, compression="zstd") as writer:
        for a, b in zip(starts, [*starts[1:], len(eps)]):
            writer.write_table(table.slice(a, b - a))
