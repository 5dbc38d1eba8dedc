"""ALOHA driver and scripted experts on gym-aloha's real MuJoCo scenes (slow: each builds a scene, CI runs them)."""

import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
pytest.importorskip("gym_aloha", reason="needs the [sim] extra (gym-aloha, dm-control, mujoco)")

from contextflow.protocol import Metadata, packb, parse_observation, unpackb  # noqa: E402
from contextflow.sim_clients import aloha_expert  # noqa: E402
from contextflow.sim_clients.aloha import MAX_STEPS, TASKS, get_task, make_aloha_env  # noqa: E402
from contextflow.sim_clients.aloha_expert import make_aloha_expert  # noqa: E402
from contextflow.sim_clients.base import Expert, SimEnv  # noqa: E402


def run_expert(task: str, episode: int):
    env = make_aloha_env(task)
    expert = make_aloha_expert(task)
    env.reset(episode)
    expert.reset(env, np.random.default_rng(episode))
    while not env.done():
        env.step(expert.act(env))
    return env, expert


@pytest.mark.slow
def test_scene_steps_and_renders_only_the_configured_cameras_at_the_configured_size():
    env = make_aloha_env("insertion", image_size=(96, 128), cameras=("top", "angle"))
    assert isinstance(env, SimEnv) and env.max_steps == MAX_STEPS == 400
    env.reset(0)
    hold = env.state().copy()
    for _ in range(5):
        env.step(hold)
    assert env.steps == 5 and not env.done()
    obs = env.observation(render=True)
    assert set(obs["images"]) == {"top", "angle"}
    for img in obs["images"].values():
        assert img.shape == (96, 128, 3) and img.dtype == np.uint8 and img.std() > 5  # a scene, not a blank
    assert not np.array_equal(obs["images"]["top"], obs["images"]["angle"])
    assert "images" not in env.observation(render=False)
    env.close()


@pytest.mark.slow
def test_observation_matches_the_protocol():
    env = make_aloha_env("transfer_cube")
    env.reset(0)
    obs = env.observation()
    assert set(obs) == {"images", "state", "prompt"}
    assert obs["images"]["top"].shape == (224, 224, 3) and obs["images"]["top"].dtype == np.uint8
    assert obs["state"].shape == (14,) and obs["state"].dtype == np.float32
    assert obs["prompt"] == TASKS["transfer_cube"].prompt == env.prompt
    meta = Metadata(preset="tiny", cameras=("top",), image_size=(224, 224), state_dim=14, action_dim=14,
                    action_horizon=50, flow_steps=10)
    parsed = parse_observation(unpackb(packb(obs)), meta)  # what a server makes of it after the wire
    np.testing.assert_array_equal(parsed.images["top"], obs["images"]["top"])
    np.testing.assert_array_equal(parsed.state, obs["state"])
    env.close()


@pytest.mark.slow
def test_reset_is_deterministic_per_episode_index():
    env = make_aloha_env("insertion")
    poses = []
    for episode in (3, 4, 3):
        env.reset(episode)
        poses.append(np.concatenate(list(env.object_poses().values())))
    np.testing.assert_array_equal(poses[0], poses[2])
    assert not np.allclose(poses[0], poses[1])
    other_seed = make_aloha_env("insertion", seed=1)
    other_seed.reset(3)
    assert not np.allclose(poses[0], np.concatenate(list(other_seed.object_poses().values())))


@pytest.mark.slow
def test_transfer_cube_expert_succeeds_by_gym_alohas_reward():
    env, expert = run_expert("transfer_cube", episode=0)
    assert isinstance(expert, Expert)
    assert env.success() and env.reward == 4 and env.steps < MAX_STEPS
    cube_z = env.object_poses()["red_box_joint"][2]
    assert cube_z > 0.1  # in the air, held by the left gripper (gym-aloha's reward 4: no table contact)


@pytest.mark.slow
@pytest.mark.parametrize("task", list(TASKS))
def test_every_tasks_expert_succeeds_on_nine_of_ten_layouts(task):
    # state-only rollouts (nothing rendered) of episodes 0-9: one scene and one expert per task
    env, expert = make_aloha_env(task), make_aloha_expert(task)
    rewards = []
    for episode in range(10):
        env.reset(episode)
        expert.reset(env, np.random.default_rng(episode))
        while not env.done():
            env.step(expert.act(env))
        rewards.append(env.reward if env.success() else 0)
    assert sum(r == 4 for r in rewards) >= 9, rewards


def test_every_task_names_gym_alohas_pieces_and_a_planner():
    from gym_aloha import utils
    from gym_aloha.constants import ASSETS_DIR
    from gym_aloha.tasks import sim

    for name, task in TASKS.items():
        assert task.name == name and (ASSETS_DIR / task.scene_xml).is_file() and (ASSETS_DIR / task.mocap_xml).is_file()
        assert callable(getattr(sim, task.sim_task)) and callable(getattr(utils, task.sample_poses))
        assert callable(getattr(aloha_expert, task.plan))
        assert all(get_task(i) is task for i in task.gym_ids)


@pytest.mark.slow
def test_expert_plans_vary_per_episode_and_repeat_per_seed():
    env = make_aloha_env("transfer_cube")
    expert = make_aloha_expert("transfer_cube")
    plans, waypoints = [], []
    for episode, rng_seed in ((0, 0), (0, 1), (0, 0)):
        env.reset(episode)
        expert.reset(env, np.random.default_rng(rng_seed))
        plans.append(expert.trajectory.copy())
        waypoints.append(np.array([w.xyz for arm in ("left", "right") for w in expert.waypoints[arm]]))
    np.testing.assert_array_equal(plans[0], plans[2])
    assert plans[0].shape == (MAX_STEPS, 14) and not np.allclose(plans[0], plans[1])
    moved = np.abs(waypoints[0] - waypoints[1]).max()
    noise = expert.noise
    assert 0 < moved <= 2 * (noise.meet + max(noise.xyz, noise.z)) + 1e-9  # two draws of small noise


@pytest.mark.slow
def test_unknown_task_is_refused_with_the_choices():
    for make in (make_aloha_env, make_aloha_expert):
        with pytest.raises(ValueError, match=rf"unknown ALOHA task 'stack_cups'.*{', '.join(TASKS)}"):
            make("stack_cups")


@pytest.mark.slow
def test_bad_action_and_unknown_camera_are_refused():
    with pytest.raises(ValueError, match="cameras"):
        make_aloha_env("transfer_cube", cameras=("wrist",))
    env = make_aloha_env("AlohaTransferCube-v0")  # gym-aloha's id names the same scene
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(14))
    env.reset(0)
    with pytest.raises(ValueError, match=r"expected shape \(14,\)"):
        env.step(np.zeros(7))
    with pytest.raises(ValueError, match="finite"):
        env.step(np.full(14, np.nan))
