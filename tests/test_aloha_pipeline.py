"""ALOHA end to end, on real gym-aloha scenes and the real commands: `contextflow-collect --sim aloha` writes a
LeRobot dataset of a suite configuration (three cameras as video, 14-d joints, the robot named in info.json),
`contextflow-train` trains on it (tiny, 2 steps) and stores ALOHA's joint layout in the checkpoint,
`contextflow-serve` serves it, and `contextflow-eval --sim aloha` runs a trial of the configuration against it to
the end. The ALOHA recipe's smoke run (`make checkpoint RECIPE=aloha SMOKE=1`) trains on the committed data.
No mocks: every step is the command a user runs, in its own process."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import ServerProcess

pytest.importorskip("gym_aloha")
pytest.importorskip("dm_control")
pytest.importorskip("pyarrow")
pytest.importorskip("av")

ROOT = Path(__file__).resolve().parent.parent
CONFIG = "pick_place/red_cube/left"  # a seen configuration (sim_clients/aloha_splits.json)
CAMERAS = ("top", "left_wrist", "right_wrist")
SIDE = 32  # the tiny preset's image size: what the dataset stores and the server asks for
MAX_STEPS = 20
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}


def command(module: str, *args: str, timeout: float = 240) -> str:
    """`python -m MODULE ARGS` (what the console script runs); its output, or the test fails with it."""
    run = subprocess.run([sys.executable, "-m", module, *args], capture_output=True, text=True, timeout=timeout,
                         env=ENV, cwd=ROOT)
    assert run.returncode == 0, f"{module} {' '.join(args)}:\n{run.stdout[-3000:]}\n{run.stderr[-3000:]}"
    return run.stdout + run.stderr


@pytest.mark.slow
@pytest.mark.timeout(400)
def test_collect_train_serve_and_evaluate_aloha(tmp_path):
    from contextflow.robots.aloha import LAYOUT, ROBOT

    data, ckpt, out = tmp_path / "data", tmp_path / "ckpt", tmp_path / "eval"
    command("contextflow.sim_clients.collect", "--sim", "aloha", "--tasks", CONFIG, "--episodes", "2",
            "--out", str(data), "--image-size", str(SIDE), "--cameras", *CAMERAS, "--video", "--labels",
            "--no-progress")
    info = json.loads((data / "meta" / "info.json").read_text())
    assert info["robot_type"] == "aloha" and info["fps"] == 50 and info["total_episodes"] == 2
    features = info["features"]
    for key in ("observation.state", "action"):
        assert features[key]["shape"] == [14] and features[key]["names"] == list(ROBOT.state_names)
    for cam in CAMERAS:
        assert features[f"observation.images.{cam}"]["dtype"] == "video"
        assert features[f"observation.images.{cam}"]["shape"] == [SIDE, SIDE, 3]
    assert {"label.target_pos", "label.destination_pos"} <= set(features)  # what the localizer trains on

    command("contextflow.train", "--data", str(data), "--recipe", "tiny", "--out", str(ckpt), "--steps", "2",
            "--batch-size", "2", "--threads", "1", "--no-progress")
    config = json.loads((ckpt / "config.json").read_text())
    assert config["robot"] == json.loads(json.dumps(LAYOUT.to_dict()))  # the robot the dataset named
    assert config["robot"]["kind"] == "joints" and config["robot"]["name"] == "aloha"
    assert (config["state_dim"], config["action_dim"]) == (14, 14)

    server = ServerProcess(["--ckpt", str(ckpt)])
    try:
        command("contextflow.sim_clients.evaluate", "--server", server.url, "--sim", "aloha", "--tasks", CONFIG,
                "--trials", "1", "--max-steps", str(MAX_STEPS), "--replan", "5", "--demo-from", str(data),
                "--out", str(out), "--no-progress")
    finally:
        assert server.stop() == 0, server.log()[-3000:]
    results = json.loads((out / "results.json").read_text())
    assert results["sim"] == "aloha" and results["total_trials"] == 1
    assert results["metadata"]["state_dim"] == results["metadata"]["action_dim"] == 14
    assert sorted(results["metadata"]["cameras"]) == sorted(CAMERAS)
    (task,) = results["tasks"]
    assert task["id"] == CONFIG and task["demo"] == f"from {data.name}"  # the demo came from the collected data
    (trial,) = task["episodes"]
    assert trial["requests"] >= 1 and 1 <= trial["steps"] <= MAX_STEPS
    # a 2-step model's actions may throw gym-aloha's physics off (a failed trial, reported); else it ran to the cap
    assert trial["steps"] == MAX_STEPS or trial["success"] or "physics_error" in trial
    assert task["physics_errors"] == int("physics_error" in trial)


@pytest.mark.timeout(300)
def test_aloha_recipe_smoke_run_trains_on_the_committed_data(tmp_path):
    """`make checkpoint RECIPE=aloha SMOKE=1`: the recipe's chain, 2 steps, on data/aloha; config.json names ALOHA's
    joints and split.json lists the held-out configurations (as contextflow-eval --tasks takes them)."""
    from contextflow.robots.aloha import LAYOUT
    from contextflow.sim_clients.aloha_suites import load_splits

    run = subprocess.run([sys.executable, str(ROOT / "recipes" / "run.py"), "aloha", "--smoke", "--out",
                          str(tmp_path)], capture_output=True, text=True, timeout=280, cwd=ROOT, env=ENV)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    final = tmp_path / "aloha"
    config = json.loads((final / "config.json").read_text())
    assert config["robot"] == json.loads(json.dumps(LAYOUT.to_dict())) and config["preset"] == "cpu"
    assert len(config["cameras"]) == 3
    assert config["action_prior"] == "demo_track" and config["demo_actions"] == 400  # every 50 Hz step replayed
    assert "correction_scale" not in config  # a sampling setting, chosen on the tuning split: the prior alone
    assert json.loads((final / "sampling.json").read_text())["correction_scale"] == 0.0
    split = json.loads((final / "split.json").read_text())
    splits = load_splits()
    assert split["unseen_rule"] == sorted(n for s in splits.values() for n in s["unseen"])
    assert split["seen_rule"] == sorted(n for s in splits.values() for n in s["seen"])
    trained = json.loads((tmp_path / "aloha_prior" / "split.json").read_text())
    assert trained["unseen_tasks"] == [] and len(trained["seen_tasks"]) == len(split["seen_rule"])


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_expert_and_open_loop_replay_need_no_server(tmp_path):
    """`contextflow-eval --policy expert|replay`: the references a policy is judged against, on the same trials and
    demo; the expert succeeds, the replay runs the demo's actions to the step cap."""
    for policy, steps in (("expert", None), ("replay", 60)):
        command("contextflow.sim_clients.evaluate", "--policy", policy, "--sim", "aloha", "--tasks", CONFIG,
                "--trials", "1", "--out", str(tmp_path / policy), "--no-progress",
                *(["--max-steps", str(steps)] if steps else []))
        results = json.loads((tmp_path / policy / "results.json").read_text())
        (task,) = results["tasks"]
        assert results["policy"] == policy and results["server"] is None and task["id"] == CONFIG
        assert task["demo"].startswith("expert, episode")
        if policy == "expert":
            assert task["successes"] == 1
        else:
            assert task["episodes"][0]["steps"] == steps and not task["episodes"][0]["success"]
    with pytest.raises(subprocess.CalledProcessError):  # the served policy needs a server
        subprocess.run([sys.executable, "-m", "contextflow.sim_clients.evaluate", "--sim", "aloha", "--tasks", CONFIG],
                       check=True, capture_output=True, env=ENV, cwd=ROOT, timeout=120)


def test_the_bundled_aloha_checkpoint_caches_a_three_camera_demo_in_160_tokens():
    """The paper's demo block on ALOHA: three cameras x 32 image tokens, 32 state and 32 action tokens = 160, encoded
    once per demo; what the served cache holds per demo (its KV and the prior's 400-row path, 238 KB in fp32; 251 KB
    served) is what /metrics reports after one set_demo."""
    import numpy as np

    from contextflow.client import ContextFlowClient
    from contextflow.model import load_checkpoint
    from contextflow.protocol import Episode

    ckpt = ROOT / "checkpoints" / "aloha"
    policy = load_checkpoint(ckpt)
    rng = np.random.default_rng(0)
    images = {c: rng.integers(0, 256, (300, 64, 64, 3), dtype=np.uint8) for c in policy.config.cameras}
    state = rng.normal(size=(300, 14)).astype(np.float32)  # a frame per step, as a robot records a demo
    demo = Episode(images=images, state=state, actions=state.copy(), prompt="pick up the banana")
    from contextflow.protocol import DemoSpec, subsample_episode

    c = policy.config
    cache = policy.encode_demo(subsample_episode(demo, DemoSpec(c.demo_frames, c.demo_states, c.demo_actions)).to_wire())
    assert len(policy.config.cameras) == 3 and cache.kv.keys[0].shape[-2] == 160
    server = ServerProcess(["--ckpt", str(ckpt), "--torch-threads", "1"])
    try:
        client = ContextFlowClient(server.url)
        client.set_demo(demo)
        served = server.metric("contextflow_demo_cache_bytes")  # beside the encoding: the localizer's demo frames
        assert cache.nbytes <= served <= cache.nbytes + 32_000, (served, cache.nbytes)
        client.close()
    finally:
        assert server.stop() == 0, server.log()[-3000:]
