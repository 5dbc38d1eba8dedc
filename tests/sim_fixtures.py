"""Helpers for the LIBERO / collect / eval tests: skip markers, a real `contextflow-serve` process, a real LIBERO
scene whose renders are counted, and a fake sim.

The fake (FakeEnv / FakeExpert) is for pure-logic cases only, where the outcome must be scripted and a real scene
cannot be made to give it cheaply: an expert that fails on a chosen init state (which one the demo comes from),
two tasks that share a prompt, a CLI error path, the real-time executor's slot accounting (a real scene's render
time would enter the timing under test). Where the claim is about what a simulator does (what is rendered, what a
failed episode is), the tests run a real LIBERO scene with short episodes (`counted_libero`)."""

from __future__ import annotations

import importlib.util
import os
import re
import shutil
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from contextflow.sim_clients.base import Expert, SimEnv

os.environ.setdefault("MUJOCO_GL", "egl")

from conftest import IN_CI  # noqa: E402

# In CI (CONTEXTFLOW_CI=1: make install puts LIBERO in) these tests never skip: without LIBERO they fail.
needs_libero = pytest.mark.skipif(
    not IN_CI and (importlib.util.find_spec("libero") is None or importlib.util.find_spec("robosuite") is None),
    reason="needs the [sim] extra and LIBERO: pip install -e '.[sim]' && pip install --no-deps libero==0.1.1",
)


class ServeProcess:
    """`contextflow-serve ARGS --port 0` as a subprocess; `.url` once it printed 'listening on ws://HOST:PORT'."""

    def __init__(self, args: list[str], timeout: float = 180.0):
        exe = shutil.which("contextflow-serve", path=str(Path(sys.executable).parent)) or shutil.which(
            "contextflow-serve")
        cmd = [exe] if exe else [sys.executable, "-m", "contextflow.server.cli"]
        self.proc = subprocess.Popen([*cmd, *args, "--port", "0", "--torch-threads", "1"], stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        self.output: list[str] = []
        self.url = ""
        self._ready = threading.Event()
        threading.Thread(target=self._read, daemon=True).start()
        if not self._ready.wait(timeout) or not self.url:
            self.close()
            raise RuntimeError("contextflow-serve did not start:\n" + "".join(self.output))

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.output.append(line)
            found = re.search(r"listening on (ws://\S+:\d+)", line)
            if found:
                self.url = found.group(1)
                self._ready.set()
        self._ready.set()

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)


def counted_libero(suite: str = "libero_object", task: str = "alphabet soup", **kwargs):
    """A real LiberoEnv (small images, fast render) that counts its camera renders: `.renders` is the number of
    camera images rendered (each camera of each rendered observation, or any other render_raw call)."""
    from contextflow.sim_clients.libero import LiberoEnv

    class Counted(LiberoEnv):
        renders = 0

        def render_raw(self, camera: str, size: int | None = None) -> np.ndarray:
            self.renders += 1
            return super().render_raw(camera, size)

    return Counted(suite, task, **{"image_size": 32, "render_size": 64, "fast_render": True, **kwargs})


class FakeEnv(SimEnv):
    """A 1-d point that must reach +1 in a few steps: exercises the loops without a simulator."""

    cameras = ("image", "wrist_image")
    state_dim, action_dim = 8, 7

    def __init__(self, image_size=(16, 16), max_steps=12, num_init_states=5, prompt="reach the goal"):
        self.image_size, self.max_steps, self.prompt = image_size, max_steps, prompt
        self.num_init_states = num_init_states
        self.resets: list[int] = []
        self.renders = 0

    def reset(self, episode_index: int) -> None:
        self.resets.append(episode_index)
        self.x, self.t = 0.0, 0

    def observation(self, render: bool = True):
        obs = {"state": np.full(8, self.x, np.float32), "prompt": self.prompt}
        if render:
            self.renders += 1
            h, w = self.image_size
            obs["images"] = {c: np.full((h, w, 3), min(255, self.t * 10), np.uint8) for c in self.cameras}
        return obs

    def step(self, action) -> None:
        self.x += float(action[0]) * 0.25
        self.t += 1

    def success(self) -> bool:
        return self.x >= 1.0

    def done(self) -> bool:
        return self.success() or self.t >= self.max_steps


class FakeExpert(Expert):
    def __init__(self, fail_on: set[int] = frozenset()):
        self.fail_on = fail_on

    def reset(self, env: FakeEnv, rng) -> None:
        self.speed = 0.0 if env.resets[-1] in self.fail_on else 1.0

    def act(self, env: FakeEnv):
        return np.array([self.speed, 0, 0, 0, 0, 0, -1], np.float32)
