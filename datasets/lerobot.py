"""LeRobotDataset reader, v2.x and v3.0, read directly with pyarrow + PyAV (LeRobot itself is not a dependency).

v2.x: meta/info.json, meta/tasks.jsonl, meta/episodes.jsonl; one parquet per episode
      (data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet) and one mp4 per episode and camera.
v3.0: meta/info.json, meta/tasks.parquet, meta/episodes/chunk-*/file-*.parquet (episode_index, tasks, length,
      data/chunk_index, data/file_index, videos/<key>/{chunk_index,file_index,from_timestamp,to_timestamp});
      many episodes per data parquet and per camera mp4.
Images are PNG in parquet (`struct<bytes, path>`) or video (AV1 by default in LeRobot 0.6). Paths come from the
`data_path`/`video_path` templates of info.json.
"""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np

from .errors import DatasetError, need_file
from .features import LABEL_PREFIX, FeatureMap, resolve
from .reader import EpisodeInfo, EpisodeReader
from .video import decode_episode

_NUMERIC = {"float16", "float32", "float64", "int8", "int16", "int32", "int64", "uint8", "uint16", "uint32",
            "uint64", "bool"}


def _read_json(path: Path, what: str):
    need_file(path, what)
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DatasetError(path, f"not valid JSON ({exc})") from exc


def _read_jsonl(path: Path, what: str) -> list[dict]:
    need_file(path, what)
    rows = []
    try:
        with open(path, encoding="utf-8") as f:
            for n, line in enumerate(f, 1):
                if line.strip():
                    try:
                        row = json.loads(line)
                    except json.JSONDecodeError as exc:
                        raise DatasetError(path, f"line {n}: not valid JSON ({exc})") from exc
                    if not isinstance(row, dict):
                        raise DatasetError(path, f"line {n}: expected a JSON object")
                    rows.append(row)
    except (OSError, UnicodeDecodeError) as exc:
        raise DatasetError(path, f"not readable ({exc})") from exc
    return rows


def read_parquet(path: Path, what: str, columns: list[str] | None = None, filters=None):
    import pyarrow as pa
    import pyarrow.parquet as pq

    need_file(path, what)
    try:
        if columns is not None:
            have = set(pq.read_schema(path).names)
            missing = [c for c in columns if c not in have]
            if missing:
                raise DatasetError(path, f"lacks columns {missing} (has {sorted(have)})")
        return pq.read_table(path, columns=columns, filters=filters)
    except DatasetError:
        raise
    except (pa.ArrowException, OSError, ValueError) as exc:
        raise DatasetError(path, f"not a readable parquet file ({exc})") from exc


def column_vectors(table, key: str, path: Path) -> np.ndarray:
    """A numeric column (scalars or fixed-length lists) -> float32 [rows, dim]."""
    import pyarrow as pa
    import pyarrow.compute as pc

    col = table.column(key).combine_chunks()
    n = len(col)
    if col.null_count:
        raise DatasetError(path, f"column {key!r} has {col.null_count} null rows")
    t = col.type
    if pa.types.is_list(t) or pa.types.is_large_list(t) or pa.types.is_fixed_size_list(t):
        lengths = np.asarray(pc.list_value_length(col).to_numpy(zero_copy_only=False))
        if n and (lengths != lengths[0]).any():
            raise DatasetError(path, f"column {key!r}: rows of different lengths {sorted(set(lengths.tolist()))}")
        values = col.flatten()
        if values.null_count:
            raise DatasetError(path, f"column {key!r} has null entries")
        arr = np.asarray(values.to_numpy(zero_copy_only=False)).reshape(n, -1)
    elif pa.types.is_integer(t) or pa.types.is_floating(t) or pa.types.is_boolean(t):
        arr = np.asarray(col.to_numpy(zero_copy_only=False)).reshape(n, 1)
    else:
        raise DatasetError(path, f"column {key!r}: expected numbers or lists of numbers, got {t}")
    try:
        return arr.astype(np.float32)
    except (TypeError, ValueError) as exc:
        raise DatasetError(path, f"column {key!r}: not numeric ({exc})") from exc


def decode_png_column(table, key: str, path: Path, root: Path, frames: np.ndarray) -> np.ndarray:
    """PNG (or JPEG) bytes in a `struct<bytes, path>` (or binary) column -> uint8 [len(frames), H, W, 3]."""
    import pyarrow as pa
    from PIL import Image, UnidentifiedImageError

    col = table.column(key).combine_chunks()
    if pa.types.is_struct(col.type):
        names = [col.type.field(i).name for i in range(col.type.num_fields)]
        data = col.field("bytes") if "bytes" in names else None
        paths = col.field("path") if "path" in names else None
    elif pa.types.is_binary(col.type) or pa.types.is_large_binary(col.type):
        data, paths = col, None
    else:
        raise DatasetError(path, f"column {key!r}: expected images as struct<bytes, path>, got {col.type}")
    out = []
    for k in frames.tolist():
        raw = data[k].as_py() if data is not None else None
        if raw is None:
            rel = paths[k].as_py() if paths is not None else None
            if not rel:
                raise DatasetError(path, f"column {key!r} row {k}: no image bytes and no image path")
            img_path = root / rel
            need_file(img_path, f"image of column {key!r}")
            raw = img_path.read_bytes()
        try:
            with Image.open(io.BytesIO(raw)) as img:
                arr = np.asarray(img.convert("RGB"), dtype=np.uint8)
        except (UnidentifiedImageError, OSError, ValueError) as exc:
            raise DatasetError(path, f"column {key!r} row {k}: not a decodable image ({exc})") from exc
        if out and arr.shape != out[0].shape:
            raise DatasetError(path, f"column {key!r}: images of different sizes {out[0].shape} and {arr.shape}")
        out.append(arr)
    return np.stack(out) if out else np.zeros((0, 1, 1, 3), np.uint8)


def dim_names(feature: dict) -> list[str] | None:
    """A vector feature's per-dim names from info.json: `names` as a list with one name per dim, or a map with one
    such list (LeRobot's ALOHA sets: {"motors": [...]}); None when the dataset does not name its dims."""
    names, shape = feature.get("names"), feature.get("shape") or [0]
    if isinstance(names, dict) and len(names) == 1:
        names = next(iter(names.values()))
    if isinstance(names, list) and len(names) == shape[0] and all(isinstance(n, str) for n in names):
        return list(names)
    return None


class LeRobotReader(EpisodeReader):
    def __init__(self, root: str | Path, features: "str | FeatureMap | dict" = "auto") -> None:
        self.root = Path(root)
        self.path = str(self.root)
        self.info_path = self.root / "meta" / "info.json"
        info = _read_json(self.info_path, "LeRobot dataset info")
        if not isinstance(info, dict):
            raise DatasetError(self.info_path, "expected a JSON object")
        self.info = info
        version = str(info.get("codebase_version", ""))
        if version.startswith("v2"):
            self.layout = 2
        elif version.startswith("v3"):
            self.layout = 3
        else:
            raise DatasetError(self.info_path, f"codebase_version: expected v2.x or v3.0, got {version!r}")
        self.version = version
        for key in ("fps", "features", "data_path"):
            if key not in info:
                raise DatasetError(self.info_path, f"missing field {key!r}")
        self.fps = float(info["fps"])
        self.robot_type = info.get("robot_type")
        feats = info["features"]
        if not isinstance(feats, dict):
            raise DatasetError(self.info_path, "features: expected an object {name: {dtype, shape, ...}}")
        self.feature_info = feats
        available = {}
        for name, ft in feats.items():
            dtype = ft.get("dtype") if isinstance(ft, dict) else None
            if dtype in ("image", "video"):
                available[name] = dtype
            elif dtype in _NUMERIC and len(ft.get("shape") or [1]) == 1:
                available[name] = "vector"
            else:
                available[name] = str(dtype)
        self.features = resolve(features, available, str(self.info_path))
        self.chunks_size = int(info.get("chunks_size", 1000))
        self._video_keys = {cam: key for cam, key in self.features.cameras if available[key] == "video"}
        self.sequential = bool(self._video_keys)
        if self._video_keys and not info.get("video_path"):
            raise DatasetError(self.info_path, f"features {sorted(self._video_keys.values())} are videos, "
                                               "but video_path is missing")
        self._where: list[dict] = []
        self.episodes = self._read_v2() if self.layout == 2 else self._read_v3()
        if not self.episodes:
            raise DatasetError(self.root / "meta", "the dataset lists no episodes")

    # -- metadata
    def _read_v2(self) -> list[EpisodeInfo]:
        meta = self.root / "meta"
        tasks = {}
        if (meta / "tasks.jsonl").exists():
            for row in _read_jsonl(meta / "tasks.jsonl", "LeRobot v2 tasks"):
                if "task_index" not in row or "task" not in row:
                    raise DatasetError(meta / "tasks.jsonl", f"row {row}: expected task_index and task")
                tasks[int(row["task_index"])] = str(row["task"])
        episodes = []
        for row in _read_jsonl(meta / "episodes.jsonl", "LeRobot v2 episode list"):
            if "episode_index" not in row or "length" not in row:
                raise DatasetError(meta / "episodes.jsonl", f"row {str(row)[:80]}: expected episode_index, length")
            ep = int(row["episode_index"])
            names = row.get("tasks") or []
            task = str(names[0]) if names else None
            chunk = ep // self.chunks_size
            data = self.root / self.info["data_path"].format(episode_chunk=chunk, episode_index=ep)
            if task is None:
                task = self._task_from_frames(data, tasks)
            videos = {cam: (self.root / self.info["video_path"].format(episode_chunk=chunk, video_key=key,
                                                                        episode_index=ep), 0.0)
                      for cam, key in self._video_keys.items()}
            self._where.append({"data": data, "videos": videos, "filter": False})
            episodes.append(EpisodeInfo(len(episodes), ep, task, int(row["length"])))
        return episodes

    def _read_v3(self) -> list[EpisodeInfo]:
        meta = self.root / "meta"
        tasks = {}
        if (meta / "tasks.parquet").exists():
            table = read_parquet(meta / "tasks.parquet", "LeRobot v3 tasks")
            names = [n for n in table.column_names if n != "task_index"]
            if "task_index" not in table.column_names or not names:
                raise DatasetError(meta / "tasks.parquet", f"expected task_index and a task column, got "
                                                           f"{table.column_names}")
            name = "task" if "task" in names else names[0]
            tasks = dict(zip(table.column("task_index").to_pylist(), map(str, table.column(name).to_pylist())))
        files = sorted((meta / "episodes").glob("chunk-*/file-*.parquet"))
        if not files:
            raise DatasetError(meta / "episodes" / "chunk-000" / "file-000.parquet",
                               "missing (LeRobot v3 episode metadata)")
        cols = ["episode_index", "length", "data/chunk_index", "data/file_index"]
        for key in self._video_keys.values():
            cols += [f"videos/{key}/chunk_index", f"videos/{key}/file_index", f"videos/{key}/from_timestamp"]
        rows = []
        for f in files:
            import pyarrow.parquet as pq

            has_tasks = "tasks" in pq.read_schema(f).names
            table = read_parquet(f, "LeRobot v3 episode metadata", cols + (["tasks"] if has_tasks else []))
            d = table.to_pydict()
            for k in range(table.num_rows):
                rows.append({c: d[c][k] for c in d})
        rows.sort(key=lambda r: r["episode_index"])
        episodes = []
        for r in rows:
            ep = int(r["episode_index"])
            data = self.root / self.info["data_path"].format(chunk_index=int(r["data/chunk_index"]),
                                                              file_index=int(r["data/file_index"]))
            names = r.get("tasks") or []
            task = str(names[0]) if names else self._task_from_frames(data, tasks, ep)
            videos = {}
            for cam, key in self._video_keys.items():
                vpath = self.info["video_path"].format(video_key=key, chunk_index=int(r[f"videos/{key}/chunk_index"]),
                                                       file_index=int(r[f"videos/{key}/file_index"]))
                videos[cam] = (self.root / vpath, float(r[f"videos/{key}/from_timestamp"]))
            self._where.append({"data": data, "videos": videos, "filter": True, "episode_index": ep})
            episodes.append(EpisodeInfo(len(episodes), ep, task, int(r["length"])))
        return episodes

    def _task_from_frames(self, data: Path, tasks: dict[int, str], ep: int | None = None) -> str:
        filters = None if ep is None else [("episode_index", "=", ep)]
        table = read_parquet(data, "LeRobot frames", ["task_index"], filters)
        if table.num_rows == 0:
            raise DatasetError(data, f"no frames of episode {ep}")
        idx = int(table.column("task_index")[0].as_py())
        if idx not in tasks:
            raise DatasetError(self.root / "meta", f"task_index {idx} is not in the task list")
        return tasks[idx]

    # -- frames
    def _frames(self, i: int, columns: list[str]):
        """The episode's rows of `columns`, sorted by frame_index."""
        import pyarrow.compute as pc

        where = self._where[i]
        path = where["data"]
        want = list(dict.fromkeys([*columns, "frame_index"]))
        if where["filter"]:
            ep = where["episode_index"]
            table = read_parquet(path, "LeRobot frames", [*want, "episode_index"], [("episode_index", "=", ep)])
        else:
            table = read_parquet(path, "LeRobot frames", want)
        if table.num_rows != self.episodes[i].length:
            raise DatasetError(path, f"episode {self.episodes[i].episode_index}: metadata says "
                                     f"{self.episodes[i].length} frames, the file holds {table.num_rows}")
        order = pc.sort_indices(table.column("frame_index"))
        return table.take(order), path

    def vector_names(self, keys: tuple[str, ...]) -> list[str] | None:
        parts = [dim_names(self.feature_info.get(k) or {}) for k in keys]
        return None if any(p is None for p in parts) else [n for p in parts for n in p]

    def low_dim(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        fm = self.features
        table, path = self._frames(i, [*fm.state, *fm.actions])
        state = np.concatenate([column_vectors(table, k, path) for k in fm.state], axis=1)
        actions = np.concatenate([column_vectors(table, k, path) for k in fm.actions], axis=1)
        return state, actions

    def labels(self, i: int) -> dict[str, np.ndarray]:
        keys = [k for k in self.feature_info if k.startswith(LABEL_PREFIX)]
        if not keys:
            return {}
        table, path = self._frames(i, keys)
        out = {}
        for key in keys:
            shape = [int(d) for d in self.feature_info[key].get("shape") or [1]]
            dtype = np.uint8 if self.feature_info[key].get("dtype") == "uint8" else np.float32
            out[key[len(LABEL_PREFIX):]] = column_vectors(table, key, path).astype(dtype).reshape(-1, *shape)
        return out

    def raw_images(self, i: int, frames: np.ndarray | None = None) -> dict[str, np.ndarray]:
        n = self.episodes[i].length
        idx = np.arange(n) if frames is None else np.asarray(frames, dtype=np.int64)
        if len(idx) and (idx.min() < 0 or idx.max() >= n):
            raise IndexError(f"frames {idx.min()}..{idx.max()} outside episode of {n}")
        out = {}
        png = [(cam, key) for cam, key in self.features.cameras if cam not in self._video_keys]
        if png:
            table, path = self._frames(i, [key for _, key in png])
            for cam, key in png:
                out[cam] = decode_png_column(table, key, path, self.root, idx)
        for cam, (vpath, start) in self._where[i]["videos"].items():
            last = int(idx.max()) + 1 if len(idx) else 0
            out[cam] = decode_episode(vpath, start, last, self.fps)[idx]
        return {cam: out[cam] for cam in self.cameras}
