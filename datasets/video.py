"""Video frames with PyAV: the frames of one episode out of an mp4 (LeRobot v2.x: one file per episode; v3.0:
all episodes of a camera in one file, each episode from its `from_timestamp`). AV1 (LeRobot's default) decodes
with the dav1d decoder in PyAV's wheels."""

from __future__ import annotations

import os

import numpy as np

from .errors import DatasetError, need_file


def decode_episode(path: str | os.PathLike, start_s: float, count: int, fps: float) -> np.ndarray:
    """uint8 [count, H, W, 3]: frame k is the one shown at start_s + k / fps (nearest, within half a frame)."""
    import av

    need_file(path, "video of a camera")
    out: np.ndarray | None = None
    filled = np.zeros(count, dtype=bool)
    try:
        with av.open(str(path)) as container:
            if not container.streams.video:
                raise DatasetError(path, "no video stream")
            stream = container.streams.video[0]
            stream.thread_type = "AUTO"
            if start_s > 0 and stream.time_base is not None:
                container.seek(int(max(0.0, start_s - 1.0 / fps) / stream.time_base), stream=stream,
                               backward=True, any_frame=False)
            for frame in container.decode(stream):
                if frame.pts is None or frame.time is None:
                    continue
                k = int(round((frame.time - start_s) * fps))
                if k < 0 or (k < count and filled[k]):
                    continue
                if k >= count:
                    break
                rgb = frame.to_ndarray(format="rgb24")
                if out is None:
                    out = np.empty((count, *rgb.shape), dtype=np.uint8)
                out[k] = rgb
                filled[k] = True
                if filled.all():
                    break
    except DatasetError:
        raise
    except (av.error.FFmpegError, OSError, ValueError) as exc:
        raise DatasetError(path, f"not a decodable video ({exc})") from exc
    if out is None or not filled.all():
        got = int(filled.sum())
        raise DatasetError(path, f"expected {count} frames from t={start_s:.3f}s at {fps} fps, decoded {got}")
    return out
