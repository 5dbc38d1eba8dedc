"""contextflow-eval: demo choice, the rollout loop with replanning, and one short trial against a real server."""

from __future__ import annotations

import json

import numpy as np
import pytest

from contextflow.protocol import Episode
from contextflow.sim_clients import evaluate as eval_mod
from contextflow.sim_clients.rollout import PolicyAgent, run_episode
from contextflow.sim_clients.sims import SIMS, SimSpec
from sim_fixtures import FakeEnv, FakeExpert, ServeProcess, counted_libero, needs_libero


@needs_libero
def test_images_are_rendered_only_at_replans():
    """A real LIBERO scene (12 steps): the cameras are rendered for the 3 replans the policy sees, nothing else."""
    env = counted_libero(max_steps=12)
    calls = []

    def infer(obs):
        calls.append(sorted(obs.get("images", {})))
        assert all(img.shape == (32, 32, 3) and img.std() > 0 for img in obs["images"].values())  # the scene's
        return np.zeros((6, 7), np.float32)

    try:
        rec = run_episode(env, 0, PolicyAgent(infer, replan_every=4), render_every=4)
    finally:
        env.close()
    assert rec.steps == 12 and not rec.success
    assert env.renders == 3 * len(env.cameras) and rec.image_steps == [0, 4, 8]
    assert calls == [["image", "wrist_image"]] * 3


def test_expert_demo_comes_from_an_init_state_no_trial_uses():
    fake = SimSpec("fake", fps=10, control_hz=20, robot_type="fake", layout="libero", suites=("s",),
                   default_suite="s",
                   list_tasks=lambda s: ["0"], resolve_task=lambda s, t: "0",
                   make_env=lambda *a, **k: FakeEnv(), make_expert=lambda env: FakeExpert(fail_on={3}))
    env = FakeEnv(num_init_states=5)
    demo, index = eval_mod.expert_demo(fake, env, after=3, seed=0, task="0")
    assert index == 4 and demo.num_steps == 4  # 3 failed, 4 is the first free init state that succeeds
    env = FakeEnv(num_init_states=5)
    _, index = eval_mod.expert_demo(fake, env, after=5, seed=0, task="0")
    assert index >= eval_mod.DEMO_LAYOUT_OFFSET  # every init state is a trial's: a fresh layout


def test_demos_match_by_prompt(tmp_path):
    ep = Episode(images={"image": np.zeros((2, 8, 8, 3), np.uint8)}, state=np.zeros((2, 8)),
                 actions=np.zeros((2, 7)), prompt="Pick Up the milk")
    ep.save(tmp_path / "a.npz")
    demos = eval_mod.load_demos(tmp_path)
    assert list(demos) == ["pick up the milk"]


@pytest.fixture(scope="module")
def tiny_server():
    server = ServeProcess(["--preset", "tiny"])
    yield server
    server.close()


@needs_libero
@pytest.mark.slow
def test_eval_runs_a_trial_against_a_real_server(tiny_server, tmp_path):
    prompt = "pick up the alphabet soup and place it in the basket"
    rng = np.random.default_rng(0)
    demo = Episode(images={c: rng.integers(0, 255, (20, 32, 32, 3), dtype=np.uint8) for c in ("image", "wrist_image")},
                   state=rng.normal(size=(20, 8)), actions=rng.uniform(-1, 1, (20, 7)), prompt=prompt)
    demo.save(tmp_path / "demo.npz")
    rc = eval_mod.main(["--server", tiny_server.url, "--sim", "libero", "--suite", "libero_object",
                        "--tasks", "alphabet soup", "--trials", "1", "--first-trial", "3", "--max-steps", "10", "--replan", "5",
                        "--demo-from", str(tmp_path), "--video", str(tmp_path / "videos"), "--out",
                        str(tmp_path / "results"), "--render-size", "64", "--fast-render", "--seed", "3",
                        "--no-progress"])
    assert rc == 0
    results = json.loads((tmp_path / "results/results.json").read_text())
    (task,) = results["tasks"]
    assert task["task"] == prompt and task["trials"] == 1 and task["demo"].startswith("from")
    assert task["episodes"][0]["steps"] == 10 and results["metadata"]["preset"] == "tiny"
    assert task["episodes"][0]["episode"] == 3  # --first-trial: the trial starts from init state 3
    assert "| **mean** |" in (tmp_path / "results/results.md").read_text()
    (video,) = (tmp_path / "videos").glob("*_trial003.mp4")
    import imageio.v2 as imageio

    frames = [f for f in imageio.get_reader(str(video), format="FFMPEG")]  # (its len() is inf)
    assert len(frames) == 10  # every control step, not only the 2 the model saw
    # rendered for people: two cameras of 256 px stacked, demo and rollout side by side (the model saw 32 px)
    assert frames[0].shape[0] == 2 * 256 and frames[0].shape[1] > 2 * 256


@needs_libero
def test_the_open_loop_replay_runs_on_libero_with_libero_s_cameras(tmp_path):
    """--policy replay (and expert) record the demo with the sim's own cameras: LIBERO's, not ALOHA's top camera
    ("the model wants cameras ['top']; LIBERO has ['image', 'wrist_image']" before)."""
    rc = eval_mod.main(["--policy", "replay", "--sim", "libero", "--suite", "libero_object", "--tasks", "0",
                        "--trials", "1", "--max-steps", "10", "--out", str(tmp_path / "results"), "--render-size",
                        "64", "--fast-render", "--no-progress"])
    assert rc == 0
    (task,) = json.loads((tmp_path / "results/results.json").read_text())["tasks"]
    assert task["episodes"][0]["steps"] == 10


@needs_libero
@pytest.mark.slow
def test_max_steps_caps_trials_not_the_experts_demo_and_prompt_override(tiny_server, tmp_path):
    rc = eval_mod.main(["--server", tiny_server.url, "--sim", "libero", "--suite", "libero_object",
                        "--tasks", "0", "--trials", "1", "--max-steps", "10", "--out", str(tmp_path / "results"),
                        "--render-size", "64", "--fast-render", "--prompt=", "--no-progress"])
    assert rc == 0  # before: the expert's demo was capped at 10 steps too ("the expert failed 8 demo attempts")
    results = json.loads((tmp_path / "results/results.json").read_text())
    (task,) = results["tasks"]
    assert task["demo"].startswith("expert") and task["episodes"][0]["steps"] == 10
    assert results["prompt_override"] == "" and "prompt sent: ''" in (tmp_path / "results/results.md").read_text()


@needs_libero
@pytest.mark.slow
def test_eval_moves_the_trials_objects_not_the_demos_and_reports_each_move(tiny_server, tmp_path):
    rc = eval_mod.main(["--server", tiny_server.url, "--sim", "libero", "--suite", "libero_object",
                        "--tasks", "7", "--trials", "2", "--max-steps", "5", "--out", str(tmp_path / "results"),
                        "--render-size", "64", "--fast-render", "--no-progress", "--move-target", "10",
                        "--move-seed", "4"])
    assert rc == 0
    results = json.loads((tmp_path / "results/results.json").read_text())
    (task,) = results["tasks"]
    assert task["demo"].startswith("expert")  # recorded before the move applies: a solved, unmoved layout
    moves = [e["moved"]["target"] for e in task["episodes"]]
    assert all(m["distance_cm"] == pytest.approx(10.0) and m["bodies"] == ["milk_1"] for m in moves)
    assert moves[0]["direction_deg"] != moves[1]["direction_deg"]  # a direction per trial
    assert "target moved 10 cm (move seed 4)" in (tmp_path / "results/results.md").read_text()


class Endless(FakeEnv):
    """FakeEnv that runs to max_steps whatever the actions: the executor's real-time slot accounting against the
    real server, with no render time of a sim in the timing (sim_fixtures: pure-logic cases). A real LIBERO scene
    cannot stand in here: one observation's render took 186 ms (32 px from 64, fast render, software EGL on a
    loaded 2-core box; 2026-12-25), several 20 ms slots, so the slots lost would be the renderer's, not the
    executor's."""

    def success(self) -> bool:
        return False


@pytest.mark.parametrize("mode", ["sync", "rtc"])
def test_rollout_in_real_time_renders_only_for_requests(tiny_server, mode):
    from contextflow.client import ContextFlowClient

    env = Endless(max_steps=40)
    with ContextFlowClient(tiny_server.url) as client:
        rng = np.random.default_rng(0)
        client.set_demo(Episode(images={c: rng.integers(0, 255, (20, 16, 16, 3), dtype=np.uint8) for c in env.cameras},
                                state=rng.normal(size=(20, 8)), actions=rng.normal(size=(20, 7)), prompt="reach"))
        agent = PolicyAgent(client, replan_every=4, mode=mode, realtime_hz=50.0, seed_for=lambda t: t)
        rec = run_episode(env, 0, agent, render_every=0)
        stats = agent.episode_stats()
        agent.close()
    assert rec.steps == 40 and [t for t, _, _ in agent.executor.trace] == list(range(40))
    assert env.renders == stats["requests"]  # images only for the requests sent
    assert stats["switches"] == stats["chunks"] - 1 and stats["switches"] + stats["others"] == 39
    if mode == "sync":
        assert rec.image_steps == list(range(0, 40, 4)) and stats["mean_delay"] == 0
    else:  # the server answers within a few 20 ms slots: the queue never runs dry, no slot is lost waiting
        assert stats["lost_waiting"] == 0 and stats["mean_delay"] >= 1


def test_execution_summary_pools_trials():
    rows = [{"switch_jump_sum": 2.0, "switches": 2, "other_jump_sum": 3.0, "others": 6, "lost_waiting": 4,
             "lost_other": 0, "mean_delay": 3.0, "mean_latency_ms": 100.0},
            {"switch_jump_sum": 1.0, "switches": 1, "other_jump_sum": 1.0, "others": 2, "lost_waiting": 0,
             "lost_other": 2, "mean_delay": 5.0, "mean_latency_ms": 120.0}]
    got = eval_mod.execution_summary(rows)
    assert got["switch_jump"] == 1.0 and got["other_jump"] == 0.5 and got["switch_ratio"] == 2.0
    assert got["lost_waiting_per_trial"] == 2.0 and got["lost_other_per_trial"] == 1.0 and got["mean_delay_steps"] == 4


def test_eval_config_refuses_an_unknown_executor_or_a_negative_latency():
    assert eval_mod.EvalConfig("ws://x").trials == 50  # the CLI's defaults
    with pytest.raises(ValueError, match="--executor"):
        eval_mod.EvalConfig("ws://x", executor="later")
    with pytest.raises(ValueError, match="--latency-ms"):
        eval_mod.EvalConfig("ws://x", latency_ms=-1.0)


def test_cli_builds_the_eval_config_from_its_flags(monkeypatch):
    got = []
    monkeypatch.setattr(eval_mod, "evaluate", lambda config: got.append(config))
    assert eval_mod.main(["--server", "ws://x", "--suite", "libero_object", "--tasks", "0", "--trials", "2",
                          "--video", "v", "--executor", "rtc", "--rtc-no-jacobian", "--no-progress"]) == 0
    (c,) = got
    assert (c.server, c.suite, c.tasks, c.trials, c.video_dir, c.executor, c.rtc_jacobian, c.progress) == (
        "ws://x", "libero_object", ["0"], 2, "v", "rtc", False, False)


@needs_libero
@pytest.mark.slow
def test_eval_with_the_rtc_executor_and_injected_latency(tiny_server, tmp_path):
    rc = eval_mod.main(["--server", tiny_server.url, "--sim", "libero", "--suite", "libero_object",
                        "--tasks", "0", "--trials", "1", "--max-steps", "30", "--out", str(tmp_path / "results"),
                        "--render-size", "64", "--fast-render", "--executor", "rtc", "--latency-ms", "100",
                        "--no-progress"])
    assert rc == 0
    results = json.loads((tmp_path / "results/results.json").read_text())
    (task,) = results["tasks"]
    assert results["executor"] == "rtc" and results["control_hz"] == 20.0 and results["rtc"]
    episode = task["episodes"][0]
    assert episode["steps"] == 30 and episode["requests"] >= 3 and episode["mean_delay"] >= 2  # 100 ms = 2 slots
    assert "switch ratio" in (tmp_path / "results/results.md").read_text()
