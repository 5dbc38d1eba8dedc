"""robots/: each robot described once. The package imports without torch or MuJoCo; LIBERO's Panda reads its hand
from the state; ALOHA's kinematics on gym-aloha's own MJCF: FK equals the sim's gripper site, IK (mink) recovers
the expert's own poses to <= 2 mm / <= 1 degree and keeps every joint inside its limits."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from contextflow.robots import ROBOTS, Arm, JointLayout, get_robot, layout_from_dict
from contextflow.robots import aloha, libero


def test_robots_and_the_localizer_import_without_torch_or_mujoco():
    code = ("import sys; sys.modules['torch'] = sys.modules['mujoco'] = sys.modules['mink'] = None\n"
            "import contextflow.retarget.localize\n"
            "import contextflow.robots as r; print(sorted(r.ROBOTS))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "['aloha', 'libero']"


def test_robots_are_found_by_name_or_by_their_datasets_robot_type():
    assert get_robot("panda") is get_robot("libero") is libero.ROBOT
    assert get_robot("aloha") is aloha.ROBOT
    with pytest.raises(ValueError, match=r"robot: unknown robot 'ur5'; expected one of \['aloha', 'libero', 'panda'\]"):
        get_robot("ur5")
    for robot in ROBOTS.values():  # every dim has a name; the layout is the checkpoint's, round-tripped
        assert len(robot.state_names) == robot.state_dim and len(robot.action_names) == robot.action_dim
        assert layout_from_dict(robot.layout.to_dict()) == robot.layout


def test_a_joint_layout_refuses_overlapping_dims_naming_the_field():
    with pytest.raises(ValueError, match=r"robot layout 'two' arms: expected arms with distinct joint and gripper "
                                         r"dims in 0..13"):
        JointLayout("two", 14, 14, (Arm("left", (0, 1, 2, 3, 4, 5), 6), Arm("right", (6, 8, 9, 10, 11, 12), 13)))
    with pytest.raises(ValueError, match=r"robot layout kind: expected one of \['hand', 'joints'\], got 'wheels'"):
        layout_from_dict({"kind": "wheels"})


def test_libero_hand_pose_is_the_states_position_and_axis_angle():
    rng = np.random.default_rng(0)
    quats = rng.normal(size=(20, 4))
    quats /= np.linalg.norm(quats, axis=1, keepdims=True)
    state = np.zeros((20, 8))
    state[:, :3] = rng.uniform(-0.5, 0.5, (20, 3))
    state[:, 3:6] = [libero.quat2axisangle(q) for q in quats]
    poses = libero.ROBOT.hand_poses(state)[:, 0]
    x, y, z, w = quats.T  # robosuite's (x, y, z, w)
    want = np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
                     2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
                     2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1).reshape(-1, 3, 3)
    np.testing.assert_allclose(poses[:, :3, :3], want, atol=1e-9)
    np.testing.assert_array_equal(poses[:, :3, 3], state[:, :3])


# ---- ALOHA, on the real gym-aloha scenes ----

@pytest.fixture(scope="module")
def expert_states():
    """The scripted expert's joint states of one transfer-cube and one insertion episode, with the sim's gripper
    site poses at each (what FK must reproduce)."""
    pytest.importorskip("gym_aloha")
    pytest.importorskip("mink")
    from contextflow.sim_clients.aloha import make_aloha_env
    from contextflow.sim_clients.aloha_expert import make_aloha_expert

    states, sites = [], []
    for task in ("transfer_cube", "insertion"):
        env = make_aloha_env(task, seed=0)
        env.reset(0)
        expert = make_aloha_expert(env.task)
        expert.reset(env, np.random.default_rng(0))
        ids = [env.physics.model.name2id(aloha.GRIPPER_SITE.format(side=s), "site") for s in aloha.ARMS]
        while not env.done():
            states.append(env.state().astype(np.float64))
            data = env.physics.data
            sites.append([(data.site_xpos[i].copy(), data.site_xmat[i].reshape(3, 3).copy()) for i in ids])
            env.step(expert.act(env.observation(render=False)))
        env.close()
    return np.array(states), sites


def test_fk_matches_the_sims_gripper_site(expert_states):
    states, sites = expert_states
    poses = aloha.Kinematics().fk(states)
    assert poses.shape == (len(states), 2, 4, 4)
    for pose, site in zip(poses, sites):
        for arm in range(2):
            np.testing.assert_allclose(pose[arm, :3, 3], site[arm][0], atol=1e-6, rtol=0)
            np.testing.assert_allclose(pose[arm, :3, :3], site[arm][1], atol=1e-6, rtol=0)


def test_ik_recovers_200_expert_poses_within_2mm_and_1_degree(expert_states):
    """From a seed far away (the episode's first state: the arms at rest), for both arms at once."""
    states, _ = expert_states
    kin = aloha.Kinematics()
    picks = np.linspace(0, len(states) - 1, 200).round().astype(int)
    targets = kin.fk(states[picks])
    pos, rot = [], []
    for target, i in zip(targets, picks):
        found = kin.ik(target, states[0])
        again = kin.fk(found.state)
        pos.append(np.linalg.norm(again[:, :3, 3] - target[:, :3, 3], axis=-1).max())
        r = np.einsum("aji,ajk->aik", again[:, :3, :3], target[:, :3, :3])
        rot.append(np.degrees(np.arccos(np.clip((np.trace(r, axis1=1, axis2=2) - 1) / 2, -1, 1))).max())
        assert (found.state[[6, 13]] == states[0][[6, 13]]).all()  # the grippers keep the seed's values
        # the expert's own branch, not the wrist's other solution (its roll joints half a turn away); near the wrist's
        # singularity its two roll joints trade a few hundredths of a radian, which moves nothing
        np.testing.assert_allclose(found.state, np.where(np.isin(np.arange(14), [6, 13]), states[0], states[i]),
                                   atol=0.5, rtol=0)
        inside(kin, found.state)
    assert max(pos) <= 0.002 and max(rot) <= 1.0, (max(pos), max(rot))


def inside(kin: aloha.Kinematics, state: np.ndarray) -> None:
    joints = state[[d for a in aloha.LAYOUT.arms for d in a.joints]]
    assert (joints >= kin.lower - 1e-9).all() and (joints <= kin.upper + 1e-9).all(), joints


def test_ik_keeps_the_joints_inside_their_limits_for_targets_out_of_reach(expert_states):
    states, _ = expert_states
    kin = aloha.Kinematics()
    target = kin.fk(states[100])
    far = target.copy()
    far[0, :3, 3] += [0.0, 0.0, 1.5]  # 1.5 m above: beyond the arm's reach
    far[1, :3, 3] += [2.0, 0.0, 0.0]
    found = kin.ik(far, states[100], max_iters=100)
    inside(kin, found.state)
    assert (found.position_error_m > 0.3).all()  # reported, not hidden
    # one arm only: the other keeps the seed's joints exactly
    left = kin.ik(target[:1], states[0], arms=("left",))
    np.testing.assert_array_equal(left.state[7:], states[0][7:])
    assert left.position_error_m[0] <= 0.002


def test_ik_follows_a_demo_row_whose_roll_joints_are_past_their_limits():
    """The expert's right-hand demos (mocap-driven; MuJoCo's limits are soft) carry forearm roll and wrist rotate
    past +-pi, and the sim follows such targets. A 2.4 cm move of such a row is found on the demo's branch (before
    the seed widened the limit there: 93 mm off, the solver first pulled the joints back inside)."""
    kin = aloha.Kinematics()
    seed = np.zeros(14)
    seed[7:13] = [0.33, 0.04, 0.32, -3.35, -0.73, 3.58]  # pick_place/green_can/right's demo, layout 0, row 240
    target = kin.fk(seed)[1:].copy()
    target[0, :3, 3] += [-0.017, -0.017, 0.0]
    found = kin.ik(target, seed, arms=("right",))
    assert found.position_error_m[0] <= 0.001 and found.rotation_error_deg[0] <= 0.5, found
    assert np.abs(found.state[7:13] - seed[7:13]).max() < 0.3  # the demo's branch, not the flipped one


# ---- a checkpoint stores its robot; the server names it when a demo does not fit ----

@pytest.fixture(scope="module")
def aloha_server(tmp_path_factory):
    from conftest import ServerProcess

    from contextflow.model import build_policy, get_config, save_checkpoint

    config = get_config("tiny", cameras=("top", "left_wrist", "right_wrist"), state_dim=14, action_dim=14,
                        robot=aloha.LAYOUT)
    path = tmp_path_factory.mktemp("aloha") / "ckpt"
    save_checkpoint(build_policy(config, seed=3), path)
    srv = ServerProcess(["--ckpt", str(path)])
    yield srv
    srv.stop()


def test_a_demo_of_another_robot_is_refused_naming_the_field_the_robot_and_its_dims(aloha_server):
    from conftest import make_episode, make_obs

    from contextflow.client import ContextFlowClient
    from contextflow.client.errors import InvalidRequestError
    from contextflow.protocol import Metadata

    client = ContextFlowClient(aloha_server.url)
    try:
        assert client.meta.extra["robot"]["name"] == "aloha" and client.meta.extra["robot"]["kind"] == "joints"
        libero_like = Metadata.from_dict({**client.meta.to_dict(), "state_dim": 8, "action_dim": 7})
        with pytest.raises(InvalidRequestError) as refused:
            client.set_demo(make_episode(libero_like, seed=0))
        assert refused.value.field == "demo.state"
        assert "a matrix [T, 14] with T >= 1 (the state of robot 'aloha')" in refused.value.message
        client.set_demo(make_episode(client.meta, seed=0))  # the session goes on serving
        assert client.infer(make_obs(client.meta, 0)).shape == (client.meta.action_horizon, 14)
    finally:
        client.close()


# ---- a joint-space demo retargeted through the kinematics (retarget/joints.py) ----

def test_the_grasping_arms_gripper_path_moves_with_the_object_and_the_rest_stays(expert_states):
    """The transfer-cube expert's first episode: its right arm grasps first. Moved by (3, -2) cm for the object and
    (-2, 3) cm for the destination, the right gripper's commanded frames follow the segment schedule within IK's
    tolerance and keep their orientation; the right arm holds the cube to the demo's end (the episode ends at the
    handover), so it carries it with the object's move throughout, and the left arm, which takes the cube from it,
    goes with it; both gripper commands are the demo's to the bit."""
    from contextflow.retarget.joints import grasping_arm, gripping, retarget_joints
    from contextflow.sim_clients.aloha import make_aloha_env
    from contextflow.sim_clients.aloha_expert import make_aloha_expert

    env = make_aloha_env("transfer_cube", seed=0)
    env.reset(0)
    expert = make_aloha_expert(env.task)
    expert.reset(env, np.random.default_rng(0))
    actions = []
    while not env.done():
        actions.append(expert.act(env.observation(render=False)))
        env.step(actions[-1])
    env.close()
    actions = np.array(actions, np.float64)
    kin = aloha.Kinematics()
    assert grasping_arm(actions, aloha.LAYOUT) == "right"
    moved = retarget_joints(actions, aloha.LAYOUT, kin, np.array([0.03, -0.02, 0]), np.array([-0.02, 0.03, 0]))
    assert moved.arm == "right" and moved.ik_error_m <= 0.002 and moved.ik_error_deg <= 1.0
    before, after = kin.fk(actions)[:, 1], kin.fk(moved.actions)[:, 1]
    np.testing.assert_allclose(after[:, :3, 3] - before[:, :3, 3], moved.shift, atol=0.002)
    np.testing.assert_allclose(after[:, :3, :3], before[:, :3, :3], atol=0.02)
    grippers = [arm.gripper for arm in aloha.LAYOUT.arms]
    np.testing.assert_array_equal(moved.actions[:, grippers], actions[:, grippers])
    # the left arm takes the cube where the right one holds it: where it closes on the cube, moved by d_obj
    left_before, left_after = kin.fk(actions)[:, 0, :3, 3], kin.fk(moved.actions)[:, 0, :3, 3]
    takes = int(np.flatnonzero(gripping(actions, aloha.LAYOUT, aloha.LAYOUT.arm("left")))[0])
    np.testing.assert_allclose(left_after[takes] - left_before[takes], [0.03, -0.02, 0], atol=0.002)
    assert moved.moved_arms == ("right", "left")
    # the schedule: the object's shift from the grasp on, to the end (the right hand never opens again)
    opened = int(np.flatnonzero(actions[:, 13] >= aloha.LAYOUT.gripper_threshold)[0])
    close = opened + int(np.flatnonzero(actions[opened:, 13] < aloha.LAYOUT.gripper_threshold)[0])
    assert not np.any(actions[close:, 13] >= aloha.LAYOUT.gripper_threshold)
    np.testing.assert_allclose(moved.shift[close:], np.tile([0.03, -0.02, 0], (len(actions) - close, 1)), atol=1e-6)
    unmoved = retarget_joints(actions, aloha.LAYOUT, kin, np.zeros(3), np.zeros(3))
    np.testing.assert_array_equal(unmoved.actions, actions)
