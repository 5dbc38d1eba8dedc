"""mp4 rollouts: the demo and the rollout side by side (cameras stacked), written with imageio-ffmpeg (H.264); and a
contact sheet per task (one row per trial, a few moments of it, framed by its outcome) as PNG."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..protocol import Episode, resize_with_pad


def _pad16(frame: np.ndarray) -> np.ndarray:
    h, w = frame.shape[:2]
    H, W = -(-h // 16) * 16, -(-w // 16) * 16
    if (H, W) == (h, w):
        return frame
    out = np.zeros((H, W, 3), dtype=np.uint8)
    out[:h, :w] = frame
    return out


def _panel(images: dict[str, np.ndarray], cameras: tuple[str, ...], size: tuple[int, int]) -> np.ndarray:
    """Cameras stacked top to bottom, each resized to size; a camera missing from images shows black."""
    h, w = size
    tiles = [resize_with_pad(images[c], h, w) if c in images else np.zeros((h, w, 3), np.uint8) for c in cameras]
    return np.concatenate(tiles, axis=0)


MIN_TILE = 128  # small model images are scaled up so the video stays watchable


def side_by_side(demo: Episode | None, rollout_frames: dict[str, list[np.ndarray]], rollout_steps: list[int],
                 cameras: tuple[str, ...], size: tuple[int, int], success: bool | None = None) -> np.ndarray:
    """uint8 [N, H', W', 3]: per rendered rollout step, the demo frame of the same step (its last frame once the
    demo is over) left, the rollout right, separated by a bar (green: success, red: failure, grey: unknown).
    Each camera tile is `size` scaled up to at least MIN_TILE pixels on its short side."""
    scale = max(1, -(-MIN_TILE // min(size)))
    size = (size[0] * scale, size[1] * scale)
    bar_color = {True: (40, 180, 60), False: (200, 40, 40), None: (128, 128, 128)}[success]
    frames = []
    demo_len = demo.num_frames if demo is not None else 0
    for k, step in enumerate(rollout_steps):
        right = _panel({c: rollout_frames[c][k] for c in rollout_frames}, cameras, size)
        if demo is not None:
            t = min(step, demo_len - 1)
            left = _panel({c: demo.images[c][t] for c in demo.images}, cameras, size)
        else:
            left = np.zeros_like(right)
        bar = np.empty((right.shape[0], 4, 3), np.uint8)
        bar[:] = bar_color
        frames.append(_pad16(np.concatenate([left, bar, right], axis=1)))
    return np.stack(frames)


def write_mp4(path: str | Path, frames: np.ndarray, fps: float) -> Path:
    import imageio.v2 as imageio

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with imageio.get_writer(path, fps=fps, codec="libx264", macro_block_size=16, quality=7,
                            ffmpeg_log_level="error") as writer:
        for frame in frames:
            writer.append_data(frame)
    return path


SHEET_MOMENTS = 6  # frames per trial on a contact sheet, evenly spaced from the first step to the last


def moments(film: dict[str, list[np.ndarray]], camera: str, n: int = SHEET_MOMENTS) -> list[np.ndarray]:
    """n frames of one camera's film, evenly spaced over the trial (first and last included)."""
    frames = film[camera]
    return [frames[i] for i in np.linspace(0, len(frames) - 1, min(n, len(frames))).astype(int)]


def contact_sheet(rows: list[tuple[str, list[np.ndarray], bool]], path: str | Path) -> Path:
    """A PNG: one row per trial (its label, its moments left to right), each frame framed green for a success and
    red for a failure; frames of one size (the film's)."""
    import imageio.v2 as imageio
    from PIL import Image, ImageDraw

    h, w = rows[0][1][0].shape[:2]
    n, pad, label_w = max(len(r[1]) for r in rows), 4, 150
    sheet = np.full((len(rows) * (h + 2 * pad), label_w + n * (w + 2 * pad), 3), 255, np.uint8)
    for i, (_, frames, success) in enumerate(rows):
        y = i * (h + 2 * pad)
        colour = (40, 180, 60) if success else (200, 40, 40)
        for j, frame in enumerate(frames):
            x = label_w + j * (w + 2 * pad)
            sheet[y:y + h + 2 * pad, x:x + w + 2 * pad] = colour
            sheet[y + pad:y + pad + h, x + pad:x + pad + w] = frame
    image = Image.fromarray(sheet)
    draw = ImageDraw.Draw(image)
    for i, (label, _, success) in enumerate(rows):
        draw.text((6, i * (h + 2 * pad) + h // 2), f"{label}\n{'success' if success else 'failure'}", fill=(0, 0, 0))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    imageio.imwrite(path, np.asarray(image))
    return path
