"""Image preparation shared by clients, server and training: channels-last uint8, resize with padding, 180° turn."""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from .errors import expected


def to_channels_last(img: np.ndarray, field: str) -> np.ndarray:
    """uint8 [H, W, 3] from [H, W, 3] or [3, H, W] (ALOHA clients often send channels first)."""
    if not isinstance(img, np.ndarray) or img.dtype != np.uint8:
        raise expected(field, "uint8 image array [H,W,3] or [3,H,W]", img)
    if img.ndim != 3:
        raise expected(field, "a rank-3 image [H,W,3] or [3,H,W]", img)
    if img.shape[-1] == 3:
        return img
    if img.shape[0] == 3:
        return np.moveaxis(img, 0, -1)
    raise expected(field, "3 color channels, first or last", img)


def rotate_180(img: np.ndarray) -> np.ndarray:
    """LIBERO renders upside down: turn [..., H, W, C] images by 180°."""
    return img[..., ::-1, ::-1, :]


@lru_cache(maxsize=64)
def _bilinear_taps(h: int, w: int, height: int, width: int) -> tuple[np.ndarray, ...]:
    """An h x w -> height x width resize's source rows y0, y1 and columns x0, x1, with the weights of the second
    ones (wy, wx) and of the first (1 - wy, 1 - wx); half-pixel centers, as PIL and OpenCV. Cached: a robot sends
    the same image size every time."""
    ys = np.clip((np.arange(height) + 0.5) * (h / height) - 0.5, 0, h - 1)
    xs = np.clip((np.arange(width) + 0.5) * (w / width) - 0.5, 0, w - 1)
    y0, x0 = ys.astype(np.intp), xs.astype(np.intp)
    y1, x1 = np.minimum(y0 + 1, h - 1), np.minimum(x0 + 1, w - 1)
    wy = (ys - y0)[:, None, None].astype(np.float32)
    wx = (xs - x0)[None, :, None].astype(np.float32)
    taps = (y0, y1, x0, x1, wy, wx, 1 - wy, 1 - wx)
    for a in taps:
        a.setflags(write=False)
    return taps


def _resize_bilinear(img: np.ndarray, height: int, width: int) -> np.ndarray:
    # [..., H, W, C] uint8 -> [..., height, width, C] uint8. The rows, then the columns, each output pixel reads are
    # gathered while still uint8 and only those are converted: the client resizes every request (a robot's hot path).
    y0, y1, x0, x1, wy, wx, vy, vx = _bilinear_taps(img.shape[-3], img.shape[-2], height, width)
    top_rows, bottom_rows = np.take(img, y0, axis=-3), np.take(img, y1, axis=-3)
    top = np.take(top_rows, x0, axis=-2).astype(np.float32) * vx + np.take(top_rows, x1, axis=-2).astype(np.float32) * wx
    bottom = (np.take(bottom_rows, x0, axis=-2).astype(np.float32) * vx
              + np.take(bottom_rows, x1, axis=-2).astype(np.float32) * wx)
    out = top * vy + bottom * wy
    np.rint(out, out=out)
    return np.clip(out, 0, 255, out=out).astype(np.uint8)


def pad_geometry(h: int, w: int, height: int, width: int) -> tuple[float, float, int, int]:
    """resize_with_pad's map from an h x w image into height x width: (scale, scale, top, left)."""
    scale = min(height / h, width / w)
    new_h, new_w = max(1, round(h * scale)), max(1, round(w * scale))
    return new_h / h, new_w / w, (height - new_h) // 2, (width - new_w) // 2


def pad_pixels(h: int, w: int, height: int, width: int) -> np.ndarray:
    """[3, 3] the pixel map (u right, v down, homogeneous; pixel i spans [i, i + 1)) of resize_with_pad from h x w to
    height x width: what a camera's calibration for the original image becomes for the resized one."""
    sy, sx, top, left = pad_geometry(h, w, height, width)
    return np.array([[sx, 0.0, left], [0.0, sy, top], [0.0, 0.0, 1.0]])


def resize_with_pad(img: np.ndarray, height: int, width: int) -> np.ndarray:
    """Fit [..., H, W, 3] uint8 into [..., height, width, 3] keeping the aspect ratio; pad with black, centered."""
    h, w = img.shape[-3], img.shape[-2]
    if (h, w) == (height, width):
        return img
    sy, sx, top, left = pad_geometry(h, w, height, width)
    new_h, new_w = round(h * sy), round(w * sx)
    resized = _resize_bilinear(img, new_h, new_w)
    out = np.zeros(img.shape[:-3] + (height, width, img.shape[-1]), dtype=np.uint8)
    out[..., top : top + new_h, left : left + new_w, :] = resized
    return out
