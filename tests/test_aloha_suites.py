"""The ALOHA suites (pick_place, uncap, put_in_box) on gym-aloha's real scene: scenes, seeded layouts, experts,
success predicates and the committed split (no mocks: every test steps MuJoCo)."""

import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
pytest.importorskip("gym_aloha", reason="needs the [sim] extra (gym-aloha, dm-control, mujoco)")

from contextflow.sim_clients import aloha_scenes as scenes  # noqa: E402
from contextflow.sim_clients.aloha import SUCCESS_REWARD, get_task, make_aloha_env  # noqa: E402
from contextflow.sim_clients.aloha_expert import make_aloha_expert  # noqa: E402
from contextflow.sim_clients.aloha_suites import (  # noqa: E402
    BASKET_REGION, CONFIGS, SUITES, list_configs, load_splits, sample_layout)
from contextflow.sim_clients.base import SimEnv  # noqa: E402

ONE_PER_SUITE = ("pick_place/banana/left", "uncap/red_marker/right", "put_in_box/red_egg/right")


def run_expert(name: str, episode: int, seed: int = 0):
    env = make_aloha_env(name, seed=seed)
    expert = make_aloha_expert(name)
    env.reset(episode)
    expert.reset(env, np.random.default_rng(episode))
    while not env.done():
        env.step(expert.act(env))
    return env


def test_configurations_have_stable_names_and_enough_kinds():
    assert len(list_configs("pick_place")) == 16 and len(scenes.PICK_OBJECTS) >= 8
    assert len(scenes.PENS) >= 4 and len(list_configs("uncap")) == 2 * len(scenes.PENS)
    assert set(list_configs("put_in_box")) == {"put_in_box/white_egg/right", "put_in_box/red_egg/right"}
    for name, config in CONFIGS.items():
        assert config.name == name and name.startswith(config.suite + "/") and config.hand in ("left", "right")
        assert get_task(name) is config  # the driver makes a configuration by its name
    assert CONFIGS["pick_place/banana/left"].prompt == \
        "pick up the banana and place it in the basket with the left hand"
    with pytest.raises(ValueError, match="suite configuration"):
        get_task("pick_place/teapot/left")


@pytest.mark.slow
@pytest.mark.parametrize("name", ONE_PER_SUITE)
def test_scene_builds_on_gym_alohas_scene_with_its_cameras(name):
    env = make_aloha_env(name, image_size=(48, 64), cameras=("top", "left_wrist", "right_wrist"))
    assert isinstance(env, SimEnv) and env.state_dim == env.action_dim == 14
    env.reset(0)
    hold = env.state().copy()
    for _ in range(3):
        env.step(hold)
    obs = env.observation(render=True)
    assert obs["state"].shape == (14,) and obs["prompt"] == CONFIGS[name].prompt
    assert set(obs["images"]) == {"top", "left_wrist", "right_wrist"}
    for img in obs["images"].values():
        assert img.shape == (48, 64, 3) and img.dtype == np.uint8 and img.std() > 3
    assert env.physics.model.nu == 16  # gym-aloha's actuators, unchanged (two per gripper)
    env.close()


@pytest.mark.slow
@pytest.mark.parametrize("name", ONE_PER_SUITE)
def test_reset_is_deterministic_by_seed_and_episode(name):
    def snapshot(env, episode):
        env.reset(episode)
        return np.concatenate([*env.object_poses().values(), *env.labels().values()])

    env, other_seed = make_aloha_env(name), make_aloha_env(name, seed=1)
    shots = [snapshot(env, episode) for episode in (3, 4, 3)]
    np.testing.assert_array_equal(shots[0], shots[2])
    assert not np.allclose(shots[0], shots[1])
    assert not np.allclose(shots[0], snapshot(other_seed, 3))


def test_layouts_put_the_basket_where_the_hand_is_named_and_one_to_three_distractors():
    for hand in ("left", "right"):
        (x0, x1), (y0, y1) = BASKET_REGION[hand]
        for seed in range(40):
            layout = sample_layout(CONFIGS[f"pick_place/green_can/{hand}"], seed)
            bx, by, _ = layout.fixtures["basket"]
            assert x0 <= bx <= x1 and y0 <= by <= y1
            assert 1 <= len(layout.distractors) <= 3 and layout.target not in layout.distractors
            target = layout.objects[layout.target][:2]
            for d in layout.distractors:
                assert np.linalg.norm(layout.objects[d][:2] - target) > 0.1  # clear of the target's grasp
    assert max(BASKET_REGION["left"][0]) < -0.15 < min(BASKET_REGION["right"][0])  # left arm's side vs the middle


@pytest.mark.slow
@pytest.mark.parametrize("name,episodes", [
    ("pick_place/red_cube/left", (0, 1)), ("pick_place/banana/right", (0, 1)),
    ("pick_place/pink_eraser/left", (2,)), ("pick_place/orange_ball/right", (2,)),
    ("uncap/blue_pen/left", (0, 1)), ("uncap/black_pen/right", (0, 1)),
    ("put_in_box/white_egg/right", (0, 1)), ("put_in_box/red_egg/right", (0,)),
])
def test_expert_succeeds_by_the_suites_predicate(name, episodes):
    for episode in episodes:
        env = run_expert(name, episode)
        assert env.success() and env.reward == SUCCESS_REWARD, (name, episode, env.reward)
        labels = env.labels()
        config = CONFIGS[name]
        if config.suite == "pick_place":  # in the basket, let go
            assert np.all(np.abs(labels["target_pos"][:2] - labels["destination_pos"][:2]) < scenes.BASKET_HALF)
        elif config.suite == "uncap":  # the cap slid off along the pen
            geom = env.layout.target.removesuffix("_joint")
            assert env.physics.named.data.qpos[geom + "_cap_joint"][0] >= 0.03
        else:  # in the box, lid shut
            assert abs(env.physics.named.data.qpos["box_lid_hinge"][0]) < 0.15
            assert np.all(np.abs(labels["target_pos"][:2] - labels["destination_pos"][:2]) < scenes.BOX_HALF[0])


@pytest.mark.slow
@pytest.mark.parametrize("name", ONE_PER_SUITE)
def test_do_nothing_never_succeeds(name):
    env = make_aloha_env(name)
    env.reset(0)
    hold = env.state().copy()
    best = 0.0
    while not env.done():
        env.step(hold)
        best = max(best, env.reward)
    assert not env.success() and best == 0 and env.steps == env.max_steps


def test_cap_gives_way_only_along_the_pen():
    physics = scenes.make_physics("uncap")
    model = physics.model
    for pen in scenes.PENS.values():
        joint = model.name2id(scenes.body_name(pen.name) + "_cap_joint", "joint")
        assert model.jnt_type[joint] == 2  # slide: the cap's one degree of freedom relative to the body
        np.testing.assert_allclose(model.jnt_axis[joint], [1, 0, 0])  # the pen's own axis
        assert model.dof_frictionloss[model.jnt_dofadr[joint]] == pytest.approx(pen.cap_force)
        assert model.body_parentid[model.jnt_bodyid[joint]] == model.name2id(scenes.body_name(pen.name), "body")
    assert len({p.cap_force for p in scenes.PENS.values()}) == len(scenes.PENS)  # pens differ in cap force too


def test_split_file_lists_every_configuration_once_and_holds_out_per_suite():
    splits = load_splits()
    assert set(splits) == set(SUITES)
    listed = []
    for suite, split in splits.items():
        seen, unseen = set(split["seen"]), set(split["unseen"])
        assert seen and unseen and not seen & unseen
        assert all(CONFIGS[n].suite == suite for n in seen | unseen)
        listed += [*seen, *unseen]
    assert sorted(listed) == sorted(CONFIGS)  # every configuration, exactly once
    assert "put_in_box/red_egg/right" in splits["put_in_box"]["unseen"]
    assert "put_in_box/white_egg/right" in splits["put_in_box"]["seen"]
    for name in splits["pick_place"]["unseen"]:  # unseen object x hand: the object is seen with the other hand
        config = CONFIGS[name]
        other = "right" if config.hand == "left" else "left"
        assert f"pick_place/{name.split('/')[1]}/{other}" in splits["pick_place"]["seen"]


@pytest.mark.slow
def test_collection_makes_a_configuration_through_the_sim_registry():
    from contextflow.sim_clients.rollout import ExpertAgent, run_episode
    from contextflow.sim_clients.sims import get_sim

    spec = get_sim("aloha")
    name = spec.resolve_task(spec.default_suite, "pick_place/white_egg/right")
    env = spec.make_env(spec.default_suite, name, (32, 32), cameras=("top", "left_wrist", "right_wrist"))
    expert = spec.make_expert(env)
    assert env.task is CONFIGS[name] and expert.task is CONFIGS[name]
    rec = run_episode(env, 0, ExpertAgent(expert, np.random.default_rng(0)), render_every=25, labels=True)
    assert rec.success
    assert set(rec.labels) >= {"target_pos", "destination_pos"}
    assert len(rec.labels["target_pos"]) == env.steps
    assert rec.images["right_wrist"][0].shape == (32, 32, 3)
    env.close()
