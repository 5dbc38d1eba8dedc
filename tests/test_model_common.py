"""Shared builders for the model tests (random demos and observations in robot units)."""

from __future__ import annotations

import numpy as np

from contextflow.model import ModelConfig


def make_demo(cfg: ModelConfig, rng: np.random.Generator, cameras: tuple[str, ...] | None = None,
              prompt: str = "pick up the bowl") -> dict:
    h, w = cfg.image_size
    cams = cfg.cameras if cameras is None else cameras
    return {"images": {c: rng.integers(0, 256, (cfg.demo_frames, h, w, 3), dtype=np.uint8) for c in cams},
            "state": rng.normal(size=(cfg.demo_states, cfg.state_dim)).astype(np.float32),
            "actions": rng.normal(size=(cfg.demo_actions, cfg.action_dim)).astype(np.float32),
            "prompt": prompt}


def make_obs(cfg: ModelConfig, rng: np.random.Generator, cameras: tuple[str, ...] | None = None,
             prompt: str | None = "pick up the bowl") -> dict:
    h, w = cfg.image_size
    cams = cfg.cameras if cameras is None else cameras
    obs = {"images": {c: rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for c in cams},
           "state": rng.normal(size=(cfg.state_dim,)).astype(np.float32)}
    if prompt is not None:
        obs["prompt"] = prompt
    return obs
