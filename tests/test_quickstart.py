"""README command (a), end to end: the bundled checkpoint served with no --ckpt, one held-out LIBERO episode with
its object moved run through the client, the outcome printed and the video written."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from sim_fixtures import needs_libero

ROOT = Path(__file__).resolve().parents[1]


@needs_libero
@pytest.mark.slow
@pytest.mark.timeout(900)
def test_quickstart_runs_a_held_out_episode_on_the_bundled_checkpoint(tmp_path):
    out = tmp_path / "qs"
    run = subprocess.run([sys.executable, str(ROOT / "scripts" / "quickstart.py"), "--out", str(out)],
                         capture_output=True, text=True, timeout=840)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    assert "RANDOM WEIGHTS" not in run.stdout
    assert "task: 'pick up the milk and place it in the basket' (held out" in run.stdout
    assert "outcome: SUCCESS" in run.stdout or "outcome: failure" in run.stdout
    # the object moved 10 cm from the layout, and the bundle (sampling.json: retarget) localized it
    assert "moved: the object [" in run.stdout and "the server found it moved [" in run.stdout
    (video,) = (out / "videos").glob("*.mp4")
    assert video.stat().st_size > 10_000 and f"video: {video}" in run.stdout
    results = json.loads((out / "results.json").read_text())
    assert results["metadata"]["preset"] == "cpu" and results["tasks"][0]["trials"] == 1
