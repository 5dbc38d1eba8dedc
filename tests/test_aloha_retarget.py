"""Retargeting on ALOHA through the same code as LIBERO's: the top camera's declared calibration (sim_clients/
aloha.py) projects the scene's objects where the render shows them, the demo's grasp point comes from the
grasping arm's kinematics (retarget/joints.py), and the localizer (retarget/localize.py) reads how far the object and
the basket moved between two seeded layouts of a real gym-aloha pick-and-place scene."""

from __future__ import annotations

import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")  # before mink imports mujoco: the scene renders headless (as the driver)
pytest.importorskip("gym_aloha")
pytest.importorskip("mink")

from contextflow.retarget.joints import grasp_points  # noqa: E402
from contextflow.retarget.localize import Camera, DemoView  # noqa: E402
from contextflow.robots.aloha import LAYOUT, Kinematics  # noqa: E402

CONFIG = "pick_place/red_cube/right"
SIDE = 128


@pytest.fixture(scope="module")
def demo():
    from contextflow.sim_clients.aloha import make_aloha_env
    from contextflow.sim_clients.aloha_expert import make_aloha_expert

    env = make_aloha_env(CONFIG, image_size=(SIDE, SIDE), cameras=("top",), seed=5)
    env.reset(0)
    expert = make_aloha_expert(env.task)
    expert.reset(env, np.random.default_rng(5))
    first, start, calibration = env.render("top"), env.labels(), env.calibration()
    actions = []
    while not env.done():
        actions.append(expert.act(env))
        env.step(actions[-1])
    assert env.success()
    yield env, np.array(actions, np.float64), first, env.render("top"), start, calibration
    env.close()


def test_the_top_cameras_calibration_projects_objects_where_the_render_shows_them(demo):
    env, _, first, _, start, calibration = demo
    assert set(calibration) == {"top"}  # the wrist cameras move: never declared
    cam = Camera(calibration["top"], (SIDE, SIDE))
    u, v = cam.project(np.asarray(start["target_pos"], np.float64))
    r, g, b = first[int(v), int(u)].astype(int)
    assert r > 150 and r > g + 80 and r > b + 80, (u, v, (r, g, b))  # the red cube's pixel is red


def test_the_demos_grasp_point_is_where_the_object_was(demo):
    _, actions, _, _, start, _ = demo
    grasp, release = grasp_points(actions, LAYOUT, Kinematics())
    assert np.linalg.norm(grasp[:2] - np.asarray(start["target_pos"])[:2]) < 0.03
    assert np.linalg.norm(release[:2] - np.asarray(start["destination_pos"])[:2]) < 0.06


def test_the_localizer_reads_the_objects_and_the_baskets_moves_between_layouts(demo):
    env, actions, first, last, start, calibration = demo
    grasp, release = grasp_points(actions, LAYOUT, Kinematics())
    view = DemoView("top", Camera(calibration["top"], (SIDE, SIDE)), first, grasp, release, last)
    errors = []
    for layout in range(100, 106):
        env.reset(layout)
        now = env.labels()
        found = view.localize({"top": env.render("top")})
        truth = np.asarray(now["target_pos"]) - np.asarray(start["target_pos"])
        errors.append(np.linalg.norm(found.d_obj[:2] - truth[:2]))
        assert found.status(trust()) != "not_found"
    assert sum(e < 0.02 for e in errors) >= 5, np.round(errors, 3)


def trust():
    from contextflow.model.sampling import SamplingConfig

    return SamplingConfig().trust()


def test_the_models_joint_path_moves_the_grasping_arm_by_the_objects_move_and_keeps_the_rest(demo):
    """model/retarget.py on a joint robot's prior path (model/prior.py's columns: the joints and grippers it aligns
    on, then the normalized actions): at the grasp the moved arm's gripper frame is the demo's moved by d_obj (IK
    within a millimetre), the other arm and every unmoved row stay bit for bit, and the states move with the actions."""
    import torch

    from contextflow.model.normalize import NormStats
    from contextflow.model.retarget import retarget

    _, actions, *_ = demo
    kin = Kinematics()
    n, k = len(actions), len(LAYOUT.align_dims)
    stats = NormStats(np.zeros(14), np.full(14, 0.5), np.full(14, 0.1), np.full(14, 2.0))
    norm = (actions - 0.1) / (2.0 + 1e-8)  # model/normalize.py's EPS is below float32's resolution here
    path = torch.from_numpy(np.concatenate([actions[:, list(LAYOUT.align_dims)], norm], 1)).float()[None]
    d_obj, d_dest = np.array([0.04, -0.03, 0.0]), np.array([0.0, 0.0, 0.0])
    reach: list[float] = []
    moved = retarget(path, torch.tensor(d_obj)[None], torch.tensor(d_dest)[None], stats, LAYOUT,
                     reach=reach)[0].double().numpy()
    assert len(reach) == 1 and 0 <= reach[0] < 2e-3  # what the reply's reach_error_m says: IK's farthest miss
    far: list[float] = []
    retarget(path, torch.tensor([[0.0, 0.6, 0.0]]), torch.tensor([[0.0, 0.6, 0.0]]), stats, LAYOUT, reach=far)
    assert far[0] > 0.01  # 60 cm to the left: out of the right arm's reach, said
    moved_actions = moved[:, k:] * (2.0 + 1e-8) + 0.1
    from contextflow.retarget.joints import gripping

    grasp = int(np.flatnonzero(gripping(actions, LAYOUT, LAYOUT.arm("right")))[0])  # where the right hand closes
    before, after = kin.fk(actions[grasp])[1, :3, 3], kin.fk(moved_actions[grasp])[1, :3, 3]
    np.testing.assert_allclose(after - before, d_obj, atol=1e-3)
    np.testing.assert_array_equal(moved[:, k:][:, :7], path[0, :, k:].numpy()[:, :7])  # the left arm: as it was
    np.testing.assert_array_equal(moved[0], path[0, 0].numpy())  # the first row: no shift yet
    right = [LAYOUT.align_dims.index(d) for d in LAYOUT.arm("right").joints]
    np.testing.assert_allclose(moved[grasp, right] - actions[grasp, 7:13], moved_actions[grasp, 7:13]
                               - actions[grasp, 7:13], atol=1e-5)  # the state moved by the action's joint change


def expert_actions(config: str) -> np.ndarray:
    """[T, 14] the scripted expert's joint targets on layout 0 of `config` (seed 5)."""
    from contextflow.sim_clients.aloha import make_aloha_env
    from contextflow.sim_clients.aloha_expert import make_aloha_expert

    env = make_aloha_env(config, image_size=(64, 64), cameras=("top",), seed=5)
    env.reset(0)
    expert = make_aloha_expert(env.task)
    expert.reset(env, np.random.default_rng(5))
    actions = []
    while not env.done():
        actions.append(expert.act(env))
        env.step(actions[-1])
    env.close()
    return np.array(actions, np.float64)


@pytest.mark.parametrize("config, other, works_on", [("uncap/blue_pen/left", "right", "object"),
                                                      ("put_in_box/white_egg/right", "left", "destination")])
def test_the_other_arm_moves_with_what_it_works_on(config, other, works_on):
    """Two-handed demos: the arm that grasps first moves as in pick-and-place; the other arm, which moves too, goes
    whole with what it works on (uncap: the cap hand with the pen; put-in-box: the lid hand with the box), each of
    its rows at the demo's own row's pose moved (IK within a millimetre where it acts: its lowest row)."""
    from contextflow.retarget.joints import retarget_joints
    actions, kin = expert_actions(config), Kinematics()
    d_obj, d_dest = np.array([0.03, -0.02, 0.0]), np.array([-0.02, 0.04, 0.0])
    moved = retarget_joints(actions, LAYOUT, kin, d_obj, d_dest)
    a = [x.name for x in LAYOUT.arms].index(other)
    before, after = kin.fk(actions)[:, a, :3, 3], kin.fk(moved.actions)[:, a, :3, 3]
    low = int(np.argmin(before[:, 2]))
    np.testing.assert_allclose(after[low] - before[low], d_obj if works_on == "object" else d_dest, atol=1e-3)
    assert set(moved.moved_arms) == {"left", "right"} and moved.ik_error_m < 2e-3
    np.testing.assert_array_equal(moved.actions[:, LAYOUT.arm(other).gripper], actions[:, LAYOUT.arm(other).gripper])
    # the grasping arm: uncap's never lets go of the pen, so it goes with the pen to the end (the cap hand pulls
    # against a hand where the demo's was); put-in-box's puts the egg down where the box is
    g = 1 - a
    end = kin.fk(moved.actions[-1:])[0, g, :3, 3] - kin.fk(actions[-1:])[0, g, :3, 3]
    np.testing.assert_allclose(end, d_obj if works_on == "object" else d_dest, atol=1e-3)
    np.testing.assert_allclose(moved.shift[-1], d_obj if works_on == "object" else d_dest, atol=1e-6)


def test_what_goes_with_a_turned_object_turns_with_it_about_the_grasp_point():
    """retarget_joints(yaw=): uncap's pen hand takes the pen turned as the pen turned (its gripper frame turned by
    yaw about the vertical, at the grasp point moved by d_obj), and the cap hand, which works on the pen in that
    hand, takes the cap where the turned pen puts it; yaw 0 moves nothing that d_obj alone does not."""
    from contextflow.retarget.joints import gripping, retarget_joints
    actions, kin = expert_actions("uncap/red_marker/left"), Kinematics()
    d, yaw = np.array([0.02, -0.03, 0.0]), 0.15
    turned = retarget_joints(actions, LAYOUT, kin, d, d, yaw=yaw)
    np.testing.assert_array_equal(retarget_joints(actions, LAYOUT, kin, d, d, yaw=0.0).actions,
                                  retarget_joints(actions, LAYOUT, kin, d, d).actions)
    assert turned.arm == "left" and turned.ik_error_m < 3e-3 and turned.ik_error_deg < 1.5
    c, s = np.cos(yaw), np.sin(yaw)
    rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    before, after = kin.fk(actions), kin.fk(turned.actions)
    close = int(np.flatnonzero(gripping(actions, LAYOUT, LAYOUT.arm("left")))[0])
    pivot = before[close, 0, :3, 3]
    np.testing.assert_allclose(after[close, 0, :3, 3], pivot + d, atol=3e-3)  # the grasp point, moved
    np.testing.assert_allclose(after[close, 0, :3, :3], rz @ before[close, 0, :3, :3], atol=0.03)  # turned
    cap = int(np.flatnonzero(gripping(actions, LAYOUT, LAYOUT.arm("right")))[0])  # where the cap hand closes
    want = pivot + d + rz @ (before[cap, 1, :3, 3] - pivot)
    np.testing.assert_allclose(after[cap, 1, :3, 3], want, atol=3e-3)


def test_the_basket_has_its_own_floor_and_a_missing_object_is_not_found():
    """checkpoints/aloha's sampling.json: a large low basket matches less well than a present object, so the
    destination's floor (localize_min_destination_score 0.3) sits under the object's (0.47); unset, it is the
    object's. A demo's object taken off the table scores under the object's floor."""
    import json
    from pathlib import Path

    from contextflow.model.sampling import SamplingConfig
    from contextflow.retarget.localize import Localization, Match

    def match(score: float) -> Match:
        return Match(point=np.zeros(3), score=score, margin=0.3, moved_m=0.05)

    served = json.loads((Path(__file__).resolve().parents[1] / "checkpoints" / "aloha" / "sampling.json").read_text())
    trust = SamplingConfig(**served).trust()
    basket_low = Localization(np.zeros(3), np.zeros(3), match(0.9), match(0.37))
    assert basket_low.status(trust) == "uncertain"  # 0.37 >= the basket's 0.3, under sure_score
    assert basket_low.status(SamplingConfig().trust()) == "not_found"  # LIBERO's one floor, 0.43
    assert Localization(np.zeros(3), np.zeros(3), match(0.45), match(0.9)).status(trust) == "not_found"
    with pytest.raises(ValueError, match="localize_min_destination_score"):
        SamplingConfig(localize_min_destination_score=2.0)


def test_a_path_moved_out_of_reach_costs_a_few_ik_steps_a_row_and_a_reachable_one_is_unchanged(demo):
    """The right arm's demo moved 60 cm to the left (the basket past the far arm): every row's IK used to run its
    full 2 x 200 iterations, over 30 s of an episode's start on this CPU; once a row is out of reach the rest take
    OUT_OF_REACH_ITERS. A path moved within reach is the one the full iterations give."""
    from contextflow.retarget import joints
    from contextflow.robots.aloha import IKResult

    class Counted(Kinematics):  # the real IK, its iterations counted
        iterations = 0

        def ik(self, *args, **kwargs) -> IKResult:
            found = super().ik(*args, **kwargs)
            Counted.iterations += found.iterations
            return found

    _, actions, *_ = demo
    far = joints.retarget_joints(actions, LAYOUT, Counted(), np.array([0.0, 0.6, 0.0]), np.array([0.0, 0.6, 0.0]))
    moved_rows = int(np.any(far.shift != 0, axis=1).sum())
    assert far.ik_error_m > joints.REACH_M  # it is out of reach
    assert Counted.iterations <= moved_rows * 2 * joints.OUT_OF_REACH_ITERS + 400, (Counted.iterations, moved_rows)
    near = (np.array([0.03, -0.02, 0.0]), np.array([-0.02, 0.04, 0.0]))
    bounded = joints.retarget_joints(actions, LAYOUT, Kinematics(), *near)
    assert bounded.ik_error_m < joints.REACH_M
    kin, unbounded = Kinematics(), None
    try:  # the same path with no bound at all
        joints.REACH_M, reach = float("inf"), joints.REACH_M
        unbounded = joints.retarget_joints(actions, LAYOUT, kin, *near)
    finally:
        joints.REACH_M = reach
    np.testing.assert_array_equal(bounded.actions, unbounded.actions)
