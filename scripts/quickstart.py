"""README command (a): start contextflow-serve on the bundled default and make one client round trip.

Until a trained checkpoint is bundled, the server runs a freshly initialized `tiny` model (it warns loudly),
so the actions are noise-shaped — the point is the whole path: server, metadata, set_demo, infer.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time

import numpy as np

from contextflow.client import ContextFlowClient
from contextflow.protocol import Episode


def start_server(args: list[str], timeout: float = 120.0) -> tuple[subprocess.Popen, str]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "contextflow.server.cli", *args, "--port", "0"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    deadline = time.monotonic() + timeout
    for line in proc.stdout:  # type: ignore[union-attr]
        print("[server]", line.rstrip())
        found = re.search(r"listening on (ws://\S+)", line)
        if found:
            return proc, found.group(1)
        if time.monotonic() > deadline:
            break
    proc.kill()
    raise SystemExit("the server did not start; see its output above")


def synthetic_episode(meta: dict, steps: int = 120, seed: int = 0) -> Episode:
    rng = np.random.default_rng(seed)
    h, w = meta["image_size"]
    return Episode(
        images={cam: rng.integers(0, 255, (steps, h, w, 3), dtype=np.uint8) for cam in meta["cameras"]},
        state=rng.normal(size=(steps, meta["state_dim"])).astype(np.float32),
        actions=rng.normal(size=(steps, meta["action_dim"])).astype(np.float32),
        prompt="pick up the milk and place it in the basket",
    )


def main() -> None:
    proc, url = start_server(["--preset", "tiny"])
    try:
        with ContextFlowClient(url) as client:
            meta = client.metadata
            print(f"connected: preset={meta['preset']} cameras={meta['cameras']} H={meta['action_horizon']}")
            episode = synthetic_episode(meta)
            client.set_demo(episode)
            h, w = meta["image_size"]
            obs = {"images": {cam: np.zeros((h, w, 3), np.uint8) for cam in meta["cameras"]},
                   "state": np.zeros(meta["state_dim"], np.float32)}
            times = []
            for _ in range(3):  # the first call warms up the server's kernels
                start = time.perf_counter()
                actions = client.infer(obs)
                times.append((time.perf_counter() - start) * 1e3)
            ms = times[-1]
            assert actions.shape == (meta["action_horizon"], meta["action_dim"]) and np.isfinite(actions).all()
            print(f"round trip OK: actions {actions.dtype} {list(actions.shape)} in {ms:.1f} ms")
    finally:
        proc.terminate()
        proc.wait(timeout=30)


if __name__ == "__main__":
    main()
