"""README command (c), end to end: the bundled ALOHA checkpoint served, one held-out ALOHA configuration run through
the client on a real gym-aloha scene, the outcome printed and the video written (three cameras, 256 px)."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("gym_aloha")
pytest.importorskip("mink")

ROOT = Path(__file__).resolve().parents[1]
CONFIG = "pick_place/banana/left"  # held out (sim_clients/aloha_splits.json)


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_aloha_quickstart_does_a_held_out_configuration_on_the_bundled_checkpoint(tmp_path):
    out = tmp_path / "aqs"
    env = {**os.environ, "MUJOCO_GL": "egl", "OMP_NUM_THREADS": "1"}
    run = subprocess.run([sys.executable, str(ROOT / "scripts" / "aloha_quickstart.py"), "--out", str(out)],
                         capture_output=True, text=True, timeout=560, env=env)
    assert f"configuration: {CONFIG}:" in run.stdout and "(held out from training" in run.stdout, run.stdout[-3000:]
    # seeded (the layouts, the expert's demo): the bundle, the demo's path moved where the server found the banana
    # and the basket, does it
    assert run.returncode == 0 and "outcome: SUCCESS" in run.stdout, run.stdout[-3000:] + run.stderr[-3000:]
    results = json.loads((out / "results.json").read_text())
    (task,) = results["tasks"]
    (trial,) = task["episodes"]
    assert task["id"] == CONFIG and trial["success"] and trial["arm"] == task["demo_arm"] == "left"
    # what the server found against the sim's truth: the banana on the trial's layout (0) less on the demo's
    from contextflow.sim_clients.aloha import make_aloha_env

    demo_layout = int(re.fullmatch(r"expert, episode (\d+)", task["demo"]).group(1))
    sim = make_aloha_env(CONFIG, image_size=(64, 64), cameras=("top",), seed=7)
    try:
        sim.reset(demo_layout)
        before = sim.labels()["target_pos"]
        sim.reset(0)
        truth = sim.labels()["target_pos"] - before
    finally:
        sim.close()
    found = np.asarray(trial["retarget"]["object_m"][:2])
    assert np.linalg.norm(found - truth[:2]) < 0.02, (found, truth)
    assert 0 <= trial["retarget"]["reach_error_m"] < 0.01  # the moved path is within the arm's reach (IK's miss)
    (video,) = (out / "videos").glob("*.mp4")
    import imageio.v2 as imageio

    frame = imageio.get_reader(video).get_data(0)
    assert frame.shape[0] >= 3 * 256 and frame.shape[1] >= 2 * 256  # three cameras, the demo beside the trial
    assert list((out / "videos").glob("*contact_sheet.png"))
