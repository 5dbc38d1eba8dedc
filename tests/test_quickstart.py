"""README command (a), end to end: the bundled checkpoint served with no --ckpt, one held-out LIBERO episode with
its object moved run through the client, the outcome printed and the video written."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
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
    # the run is seeded (the move, the expert's demo, the flow noise): the bundled model succeeds
    assert "outcome: SUCCESS" in run.stdout, run.stdout[-3000:]
    # the object moved 10 cm from the layout, and the bundle (sampling.json: retarget) localized it
    assert "moved: the object [" in run.stdout and "the server found it moved [" in run.stdout
    (video,) = (out / "videos").glob("*.mp4")
    assert video.stat().st_size > 10_000 and f"video: {video}" in run.stdout
    results = json.loads((out / "results.json").read_text())
    task = results["tasks"][0]
    assert results["metadata"]["preset"] == "cpu" and task["trials"] == 1 and task["successes"] == 1
    # what the server found against the sim's truth: the milk in the trial's first frame (init state 0, moved 10 cm
    # with the quickstart's move seed) less where it stood in the demo's (the expert's init state, as reported)
    demo_init = int(re.fullmatch(r"expert, episode (\d+)", task["demo"]).group(1))
    found = np.array(task["episodes"][0]["retarget"]["object_m"][:2])
    truth = _milk_shift(demo_init, trial_init=0, move_cm=10.0, seed=7)
    assert np.linalg.norm(found - truth) < 0.02, (found, truth)


def _milk_shift(demo_init: int, trial_init: int, move_cm: float, seed: int) -> np.ndarray:
    """[2] m: how far the milk stands from where it stood at the demo's start, at the trial's start (resets only)."""
    from contextflow.sim_clients.displace import Move
    from contextflow.sim_clients.sims import get_sim

    spec = get_sim("libero")
    env = spec.make_env("libero_object", spec.resolve_task("libero_object", "milk"), (64, 64), render=False)
    try:
        target, _ = env.target_and_destination()
        env.reset(demo_init)
        before = env.body_pose(target)[0]
        env.move = Move(target_cm=(move_cm, move_cm), seed=seed)
        env.reset(trial_init)
        return (env.body_pose(target)[0] - before)[:2]
    finally:
        env.close()
