"""The LIBERO driver on real LIBERO scenes, its setup step, and the scripted expert (slow ones build a scene)."""

from __future__ import annotations

import numpy as np
import pytest

from sim_fixtures import needs_libero

pytestmark = needs_libero


@pytest.fixture(scope="module")
def object_env():
    from contextflow.sim_clients.libero import LiberoEnv

    env = LiberoEnv("libero_object", "alphabet soup", image_size=(64, 64), render_size=96)
    yield env
    env.close()


def test_setup_is_idempotent_and_makes_libero_importable_without_a_prompt():
    from contextflow.sim_clients import setup_libero

    first = setup_libero.setup()
    assert setup_libero.setup() == first and setup_libero.is_set_up()
    assert (first / "config.yaml").read_text().count(":") >= 5
    assert (setup_libero.libero_root() / "assets" / "scenes").is_dir()
    assert setup_libero.main(["--check"]) == 0


def test_tasks_found_by_index_and_by_language():
    from contextflow.sim_clients.libero import MAX_STEPS, find_task, list_tasks

    for suite, n in (("libero_spatial", 10), ("libero_object", 10), ("libero_goal", 10), ("libero_10", 10),
                     ("libero_90", 90)):
        assert len(list_tasks(suite)) == n
    milk = find_task("libero_object", "pick up the milk and place it in the basket")
    assert find_task("libero_object", str(milk.index)) == milk == find_task("libero_object", "MILK")
    assert milk.max_steps == MAX_STEPS["libero_object"] == 280
    with pytest.raises(ValueError, match="ambiguous"):
        find_task("libero_spatial", "black bowl")
    with pytest.raises(ValueError, match="unknown LIBERO suite"):
        find_task("libero_nope", 0)


def test_init_states_load_without_unpickling_arbitrary_objects():
    from contextflow.sim_clients.libero import find_task, load_init_states

    states = load_init_states(find_task("libero_spatial", 0).init_states_path)
    assert states.dtype == np.float64 and states.ndim == 2 and states.shape[0] == 50


class _Payload:
    """What a hostile init-states file holds: unpickling it runs `touch MARKER`."""

    def __init__(self, marker: str) -> None:
        self.marker = marker

    def __reduce__(self):
        import os

        return os.system, (f"touch {self.marker}",)


def test_an_init_states_file_with_a_pickled_payload_is_refused_and_never_runs(tmp_path):
    """load_init_states's promise, against a file that would run a command if unpickled (a `__reduce__` payload
    beside a real array, saved by torch as LIBERO's files are): refused, and the command never ran."""
    import pickle

    import torch

    from contextflow.sim_clients.libero import load_init_states

    marker = tmp_path / "ran"
    path = tmp_path / "hostile.pruned_init"
    torch.save([np.zeros((2, 3)), _Payload(str(marker))], path)
    with pytest.raises(pickle.UnpicklingError, match="system"):
        load_init_states(path)
    assert not marker.exists()
    torch.load(path, weights_only=False)  # the same file, unpickled without the guard, does run it
    assert marker.exists()


def test_quat2axisangle_matches_a_known_rotation():
    from contextflow.sim_clients.libero import quat2axisangle

    half = np.pi / 4  # 90° about z
    np.testing.assert_allclose(quat2axisangle([0, 0, np.sin(half), np.cos(half)]), [0, 0, np.pi / 2], atol=1e-9)
    np.testing.assert_allclose(quat2axisangle([0, 0, 0, 1]), 0)


@pytest.mark.slow
def test_scene_steps_and_renders_both_cameras_turned_180(object_env):
    from contextflow.protocol import resize_with_pad, rotate_180
    from contextflow.sim_clients.libero import SETTLE_ACTION

    env = object_env
    env.reset(0)
    assert env.steps == 0 and not env.done() and env.max_steps == 280
    obs = env.observation(render=True)
    assert set(obs["images"]) == {"image", "wrist_image"} and obs["prompt"] == env.prompt
    for img in obs["images"].values():
        assert img.shape == (64, 64, 3) and img.dtype == np.uint8 and img.std() > 5
    raw = env.render_raw("image")
    assert raw.shape == (96, 96, 3)
    np.testing.assert_array_equal(obs["images"]["image"], resize_with_pad(rotate_180(raw), 64, 64))
    assert not np.array_equal(obs["images"]["image"], resize_with_pad(raw, 64, 64))
    state = obs["state"]
    assert state.shape == (8,) and state.dtype == np.float32
    assert abs(abs(state[3]) - np.pi) < 0.3  # axis-angle of a hand pointing down: about pi about x
    assert "images" not in env.observation(render=False)
    up = SETTLE_ACTION.copy()
    up[2] = 1.0
    for _ in range(5):
        env.step(up)
    assert env.steps == 5 and env.observation(render=False)["state"][2] > state[2] + 0.02
    env.reset(0)  # deterministic reset to the suite's init state
    np.testing.assert_allclose(env.observation(render=False)["state"], state, atol=1e-5)


@pytest.mark.slow
def test_expert_solves_a_libero_object_task_by_libero_s_predicate(object_env):
    from contextflow.sim_clients.libero_expert import LiberoPickPlaceExpert
    from contextflow.sim_clients.rollout import ExpertAgent, run_episode

    expert = LiberoPickPlaceExpert()
    assert expert.supports(object_env)
    rec = run_episode(object_env, 3, ExpertAgent(expert, np.random.default_rng(3)), render_every=0)
    assert rec.success and rec.steps < object_env.max_steps
    assert object_env.raw._check_success()  # LIBERO's own predicate, asked directly
    assert len(rec.actions) == rec.steps and not rec.images
    acts = np.stack(rec.actions)
    # labels are the clean commands: translation up to the episode's jittered speed (max_speed x 1.2; OSC clips
    # at 1), rotation clipped at 1, the gripper -1/+1
    cfg = expert.cfg
    assert acts.shape[1] == 7 and np.all(np.abs(acts[:, :3]) <= cfg.max_speed * (1 + cfg.jitter) + 1e-6)
    assert np.all(np.abs(acts[:, 3:]) <= 1.0) and {-1.0, 1.0} <= set(acts[:, 6].tolist())


@pytest.mark.slow
def test_collection_records_the_expert_s_clean_command_not_the_executed_noisy_action(object_env):
    """DART-style labels: the noise perturbs what runs in the sim, the recorded label is what the expert meant."""
    from contextflow.sim_clients.libero_expert import LiberoPickPlaceExpert
    from contextflow.sim_clients.rollout import ExpertAgent, run_episode

    class Executed(ExpertAgent):  # the real expert; also remembers what it handed to env.step
        def act(self, obs):
            self.executed.append(super().act(obs))
            return self.executed[-1]

    agent = Executed(LiberoPickPlaceExpert(), np.random.default_rng(5))
    agent.executed = []
    rec = run_episode(object_env, 4, agent, render_every=0)
    assert rec.success
    executed, labels = np.stack(agent.executed), np.stack(rec.actions)
    diff = executed[:, :6] - labels[:, :6]
    moving = np.abs(diff).sum(1) > 0  # the steps where the expert added noise (not the gripper holds)
    assert moving.mean() > 0.5
    assert 0.02 < diff[moving].std() < 0.04  # N(0, 0.03), clipped at +-1
    np.testing.assert_array_equal(executed[:, 6], labels[:, 6])  # the gripper is never perturbed
    # the clean commands are a smooth controller output: far smaller step-to-step changes than the noisy ones
    assert np.abs(np.diff(labels[moving, :3], axis=0)).mean() < 0.8 * np.abs(np.diff(executed[moving, :3], axis=0)).mean()
