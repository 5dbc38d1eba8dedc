"""Collation: plain dicts (robot units, numpy) -> padded, normalized tensors. One path for serving and training.

Inputs are the dicts documented in docs/INTERFACES.md:
- demo: {"images": {cam: uint8 [F, H, W, 3]}, "state": f32 [N2, Ds], "actions": f32 [N3, Da], "prompt": str},
  already subsampled (F <= demo_frames, N2 <= demo_states, N3 <= demo_actions; shorter ones are padded + masked);
- observation: {"images": {cam: uint8 [H, W, 3]}, "state": f32 [Ds], "prompt": str (optional)}.
A camera missing from the dict is masked out (e.g. LIBERO has no right wrist camera). Images must already have the
model's size (resizing lives in contextflow.protocol, shared with the client).
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any

import numpy as np
import torch

from .config import ModelConfig
from .normalize import NormStats, pad_to
from .text import tokenize


def _to(obj: Any, device: torch.device | str) -> Any:
    return type(obj)(**{f.name: (getattr(obj, f.name).to(device) if isinstance(getattr(obj, f.name), torch.Tensor)
                                 else _to(getattr(obj, f.name), device)) for f in fields(obj)})


@dataclass
class DemoBatch:
    images: torch.Tensor  # uint8 [B, C, F, H, W, 3]
    frame_mask: torch.Tensor  # bool [B, C, F]
    state: torch.Tensor  # f32 [B, N2, pad_dim], normalized
    state_mask: torch.Tensor  # bool [B, N2]
    actions: torch.Tensor  # f32 [B, N3, pad_dim], normalized
    action_mask: torch.Tensor  # bool [B, N3]
    prompt_tokens: torch.Tensor  # long [B, L]
    prompt_mask: torch.Tensor  # bool [B, L]

    def to(self, device: torch.device | str) -> "DemoBatch":
        return _to(self, device)


@dataclass
class ObsBatch:
    images: torch.Tensor  # uint8 [B, C, H, W, 3]
    image_mask: torch.Tensor  # bool [B, C]
    state: torch.Tensor  # f32 [B, pad_dim], normalized
    prompt_tokens: torch.Tensor  # long [B, L]
    prompt_mask: torch.Tensor  # bool [B, L]
    has_prompt: torch.Tensor  # bool [B]: False -> use the demo's prompt

    def to(self, device: torch.device | str) -> "ObsBatch":
        return _to(self, device)


@dataclass
class TrainBatch:
    demos: DemoBatch  # [Bd, ...]: each demo encoded once ...
    demo_index: torch.Tensor  # long [B]: ... and reused by every sample that points at it
    obs: ObsBatch  # [B, ...]
    actions: torch.Tensor  # f32 [B, H, pad_dim], normalized target chunk
    action_valid: torch.Tensor  # bool [B, H]: False past the episode's end

    def to(self, device: torch.device | str) -> "TrainBatch":
        return _to(self, device)


def _check_image(img: Any, shape: tuple[int, ...], field: str) -> np.ndarray:
    img = np.asarray(img)
    if img.dtype != np.uint8:
        raise ValueError(f"{field}: expected uint8, got {img.dtype}")
    if img.shape[-3:] != shape[-3:] or img.ndim != len(shape):
        raise ValueError(f"{field}: expected shape {shape}, got {img.shape}")
    return img


def _check_rows(x: Any, dim: int, max_rows: int | None, field: str) -> np.ndarray:
    x = np.asarray(x, dtype=np.float32)
    want = (max_rows, dim) if max_rows is not None else (dim,)
    if x.ndim != len(want) or x.shape[-1] != dim or (max_rows is not None and not 0 < x.shape[0] <= max_rows):
        raise ValueError(f"{field}: expected shape {'[<=%d, %d]' % want if max_rows else [dim]}, got {list(x.shape)}")
    if not np.all(np.isfinite(x)):
        raise ValueError(f"{field}: contains NaN or inf")
    return x


class Collator:
    """Turns dicts into batches for one model (config + norm stats + tokenizer)."""

    def __init__(self, config: ModelConfig, stats: NormStats, tokenizer: Any) -> None:
        self.config, self.stats, self.tokenizer = config, stats, tokenizer

    def _cameras(self, images: dict, field: str) -> None:
        unknown = sorted(set(images) - set(self.config.cameras))
        if unknown:
            raise ValueError(f"{field}: unknown cameras {unknown}; the model has {list(self.config.cameras)}")

    def demos(self, demos: list[dict]) -> DemoBatch:
        c = self.config
        h, w = c.image_size
        ncam, nf, p = len(c.cameras), c.demo_frames, c.pad_dim
        images = np.zeros((len(demos), ncam, nf, h, w, 3), np.uint8)
        frame_mask = np.zeros((len(demos), ncam, nf), bool)
        state = np.zeros((len(demos), c.demo_states, p), np.float32)
        state_mask = np.zeros((len(demos), c.demo_states), bool)
        actions = np.zeros((len(demos), c.demo_actions, p), np.float32)
        action_mask = np.zeros((len(demos), c.demo_actions), bool)
        for i, d in enumerate(demos):
            self._cameras(d["images"], "demo.images")
            for j, cam in enumerate(c.cameras):
                if cam in d["images"]:
                    img = _check_image(d["images"][cam], (nf, h, w, 3), f"demo.images.{cam}")
                    if not 0 < img.shape[0] <= nf:
                        raise ValueError(f"demo.images.{cam}: expected 1..{nf} frames (subsampled), got {img.shape[0]}")
                    images[i, j, : img.shape[0]] = img
                    frame_mask[i, j, : img.shape[0]] = True
            s = _check_rows(d["state"], c.state_dim, c.demo_states, "demo.state")
            a = _check_rows(d["actions"], c.action_dim, c.demo_actions, "demo.actions")
            state[i, : len(s)] = pad_to(self.stats.normalize_state(s), p)
            state_mask[i, : len(s)] = True
            actions[i, : len(a)] = pad_to(self.stats.normalize_actions(a), p)
            action_mask[i, : len(a)] = True
        ids, mask = tokenize(self.tokenizer, [d.get("prompt") or "" for d in demos], c.max_text_tokens)
        t = torch.from_numpy
        return DemoBatch(t(images), t(frame_mask), t(state), t(state_mask), t(actions), t(action_mask), t(ids),
                         t(mask))

    def observations(self, observations: list[dict]) -> ObsBatch:
        c = self.config
        h, w = c.image_size
        images = np.zeros((len(observations), len(c.cameras), h, w, 3), np.uint8)
        image_mask = np.zeros((len(observations), len(c.cameras)), bool)
        state = np.zeros((len(observations), c.pad_dim), np.float32)
        for i, o in enumerate(observations):
            self._cameras(o["images"], "observation.images")
            for j, cam in enumerate(c.cameras):
                if cam in o["images"]:
                    images[i, j] = _check_image(o["images"][cam], (h, w, 3), f"observation.images.{cam}")
                    image_mask[i, j] = True
            s = _check_rows(o["state"], c.state_dim, None, "observation.state")
            state[i] = pad_to(self.stats.normalize_state(s), c.pad_dim)
        prompts = [o.get("prompt") or "" for o in observations]
        ids, mask = tokenize(self.tokenizer, prompts, c.max_text_tokens)
        has = np.array([bool(p) for p in prompts])
        t = torch.from_numpy
        return ObsBatch(t(images), t(image_mask), t(state), t(ids), t(mask), t(has))

    def prev_chunks(self, requests: list[dict | None]) -> tuple[torch.Tensor, torch.Tensor]:
        """Real-time chunking targets: each request's "prev_actions" (robot units, [n <= H, Da]; None: no request)
        -> (normalized, zero-padded Y f32 [B, H, pad_dim], rows long [B] = n, 0 without a request)."""
        c = self.config
        target = np.zeros((len(requests), c.action_horizon, c.pad_dim), np.float32)
        rows = np.zeros(len(requests), np.int64)
        for i, r in enumerate(requests):
            if r is None:
                continue
            a = _check_rows(r["prev_actions"], c.action_dim, c.action_horizon, "rtc.prev_actions")
            target[i, : len(a)] = pad_to(self.stats.normalize_actions(a), c.pad_dim)
            rows[i] = len(a)
        return torch.from_numpy(target), torch.from_numpy(rows)

    def training(self, observations: list[dict], actions: list[np.ndarray], demos: list[dict],
                 demo_index: list[int] | None = None) -> TrainBatch:
        """Samples (observation, target chunk [<=H, Da] robot units) with their demos; demo_index[i] names the demo
        of sample i (default: one demo per sample)."""
        c = self.config
        if demo_index is None:
            demo_index = list(range(len(observations)))
        if len(demo_index) != len(observations) or len(actions) != len(observations):
            raise ValueError("training batch: observations, actions and demo_index must have the same length")
        if any(not 0 <= k < len(demos) for k in demo_index):
            raise ValueError(f"training batch: demo_index out of range 0..{len(demos) - 1}")
        target = np.zeros((len(actions), c.action_horizon, c.pad_dim), np.float32)
        valid = np.zeros((len(actions), c.action_horizon), bool)
        for i, a in enumerate(actions):
            a = _check_rows(a, c.action_dim, c.action_horizon, "actions")
            target[i, : len(a)] = pad_to(self.stats.normalize_actions(a), c.pad_dim)
            valid[i, : len(a)] = True
        return TrainBatch(self.demos(demos), torch.tensor(demo_index, dtype=torch.long),
                          self.observations(observations), torch.from_numpy(target), torch.from_numpy(valid))
