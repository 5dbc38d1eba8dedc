"""The robot's layout (robots/layout.py, `ModelConfig.robot`): stored with the checkpoint, an old checkpoint loads as
LIBERO, a prior model without a layout is refused naming the field, ALOHA's joint prior replays the demo's joint
targets from the aligned row, and the prior,
the retargeting and the grasp points read the declared dims (a permuted layout gives the permuted answer)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from test_model_common import make_demo, make_obs

from contextflow.model import build_policy, get_config, load_checkpoint, save_checkpoint
from contextflow.model.checkpoint import CheckpointError
from contextflow.model.config import ModelConfig
from contextflow.robots import RobotLayout
from contextflow.robots.libero import LAYOUT as LIBERO
from contextflow.retarget.localize import demo_points
from contextflow.model.normalize import NormStats
from contextflow.model.prior import demo_path, prior_chunk
from contextflow.model.retarget import retarget

pytestmark = pytest.mark.usefixtures("one_torch_thread")
BUNDLE = Path(__file__).resolve().parent.parent / "checkpoints" / "default"

# LIBERO's meanings at other places: state [fingers 0-1, axis-angle 2-4, xyz 5-7], actions [gripper 0 (negative
# closes), rotation 1-3, xyz 4-6]; and another pace and tracking span, so that reading LIBERO's shows
PERMUTED = RobotLayout("permuted", state_dim=8, action_dim=7, hand_pos=(5, 6, 7), hand_rot=(2, 3, 4), fingers=(0, 1),
                       hand_action=(4, 5, 6), action_m=0.1, step_m=0.02, gripper_action=0, gripper_closes=-1,
                       track_rows=3)
SAME_PACE = dataclasses.replace(LIBERO, action_m=0.1, step_m=0.02, track_rows=3)  # LIBERO's dims, PERMUTED's pace
STATE_AT = list(PERMUTED.align_dims)  # where LIBERO's state dim i sits in the permuted state
ACTION_AT = [4, 5, 6, 1, 2, 3, 0]  # where LIBERO's action dim i sits in the permuted actions


def permuted(state: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    s, a = np.zeros_like(state), np.zeros_like(actions)
    s[..., STATE_AT], a[..., ACTION_AT] = state, actions
    a[..., 0] *= -1  # PERMUTED's gripper closes negative
    return s, a


def pick_place(n: int = 100) -> tuple[np.ndarray, np.ndarray]:
    """LIBERO-ordered: descend with open fingers, close at row 40, lift, carry along y, open at row 90."""
    k = np.arange(n)
    state = np.zeros((n, 8), np.float32)
    state[:, 1] = np.interp(k, [0, 60, 75, 100], [0.0, 0.0, 0.3, 0.3])
    state[:, 2] = np.interp(k, [0, 20, 38, 50, 60, 75, 88, 100], [0.3, 0.3, 0.1, 0.1, 0.3, 0.3, 0.2, 0.2])
    state[:, 3] = np.linspace(0.1, 0.4, n)
    state[:, 6] = np.where((k >= 40) & (k < 90), 0.01, 0.04)
    state[:, 7] = -state[:, 6]
    actions = np.random.default_rng(0).normal(0, 0.3, (n, 7)).astype(np.float32)
    actions[:, 6] = np.where((k >= 40) & (k < 90), 1.0, -1.0)
    return state, actions


def path_of(state: np.ndarray, actions: np.ndarray, layout: RobotLayout) -> torch.Tensor:
    s, a = torch.from_numpy(state)[None], torch.from_numpy(actions)[None]
    ones = lambda x: torch.ones(x.shape[:2], dtype=torch.bool)  # noqa: E731
    return demo_path(s, ones(s), a, ones(a), NormStats.identity(8, 7), layout)


def test_the_prior_and_the_retargeting_read_the_declared_dims():
    state, actions = pick_place()
    p_state, p_actions = permuted(state, actions)
    stats = NormStats.identity(8, 7)
    path, p_path = path_of(state, actions, SAME_PACE), path_of(p_state, p_actions, PERMUTED)
    torch.testing.assert_close(p_path[..., :8], path[..., :8], rtol=0, atol=0)  # the path keeps the layout's order
    now = state[30] + np.float32(0.01)
    p_now = permuted(now, actions[0])[0]
    for track in (False, True):
        chunk = prior_chunk(path, torch.from_numpy(now)[None], stats, 20, track, layout=SAME_PACE)
        p_chunk = prior_chunk(p_path, torch.from_numpy(p_now)[None], stats, 20, track, layout=PERMUTED)
        torch.testing.assert_close(p_chunk[..., ACTION_AT[:6]], chunk[..., :6], rtol=0, atol=1e-7)
    d_obj, d_dest = torch.tensor([[0.1, -0.05, 0.0]]), torch.tensor([[0.0, 0.08, 0.0]])
    out, p_out = retarget(path, d_obj, d_dest, stats, SAME_PACE), retarget(p_path, d_obj, d_dest, stats, PERMUTED)
    assert (out - path)[0, :, :3].abs().max() > 0.05  # it moved
    torch.testing.assert_close(p_out[..., :8], out[..., :8], rtol=0, atol=1e-7)
    torch.testing.assert_close(p_out[..., [8 + d for d in ACTION_AT[:6]]], out[..., 8:14], rtol=0, atol=1e-6)
    tracked = prior_chunk(path, torch.from_numpy(now)[None], stats, 20, True, layout=SAME_PACE)
    plain = prior_chunk(path, torch.from_numpy(now)[None], stats, 20, False, layout=SAME_PACE)
    assert (tracked - plain)[0, 3:].abs().max() == 0 and (tracked - plain)[0, :3, :3].abs().max() > 0  # 3 rows
    grasp, release = demo_points(state, actions, LIBERO)
    np.testing.assert_array_equal(demo_points(p_state, p_actions, PERMUTED), (grasp, release))
    np.testing.assert_allclose(grasp, state[40, :3], atol=1e-7)


def test_a_policy_samples_its_prior_on_its_configs_layout():
    """Through the policy (the prior alone: correction_scale 0), a model of the permuted layout answers what a
    LIBERO-ordered one answers, permuted."""
    answers = []
    for layout, flip in ((SAME_PACE, False), (PERMUTED, True)):
        cfg = get_config("tiny", action_prior="demo_track", robot=layout)
        policy = build_policy(cfg, seed=1)
        policy.set_sampling(policy.sampling.replace(correction_scale=0.0))
        rng = np.random.default_rng(3)
        demo, obs = make_demo(cfg, rng), make_obs(cfg, rng)
        demo["state"], demo["actions"] = pick_place(cfg.demo_states)
        obs["state"] = demo["state"][30] + np.float32(0.01)
        if flip:
            demo["state"], demo["actions"] = permuted(demo["state"], demo["actions"])
            obs["state"] = permuted(obs["state"], demo["actions"][0])[0]
        answers.append(policy.sample_actions([obs], [policy.encode_demo(demo)])[0])
    np.testing.assert_allclose(answers[1][:, ACTION_AT[:6]], answers[0][:, :6], atol=1e-6, rtol=0)


def test_the_layout_round_trips_through_a_saved_checkpoint(tmp_path):
    policy = build_policy(get_config("tiny", action_prior="demo_track", robot=PERMUTED), seed=2)
    save_checkpoint(policy, tmp_path / "ckpt")
    stored = json.loads((tmp_path / "ckpt" / "config.json").read_text())["robot"]
    assert stored["name"] == "permuted" and stored["hand_pos"] == [5, 6, 7] and stored["gripper_closes"] == -1
    assert load_checkpoint(tmp_path / "ckpt").config.robot == PERMUTED


def test_a_checkpoint_without_a_layout_loads_as_libero(tmp_path):
    """Every checkpoint before layouts were stored was LIBERO's (the bundle is one): without "robot" a config of
    LIBERO's dims loads as LIBERO, a plain one of other dims without a layout, a prior one of other dims is refused."""
    bundle = json.loads((BUNDLE / "config.json").read_text())
    assert "robot" not in bundle and ModelConfig.from_dict(bundle).robot == LIBERO
    save_checkpoint(build_policy(get_config("tiny", action_prior="demo_track", robot=LIBERO), seed=2), tmp_path / "c")
    config = tmp_path / "c" / "config.json"
    old = {k: v for k, v in json.loads(config.read_text()).items() if k != "robot"}
    config.write_text(json.dumps(old))
    assert load_checkpoint(tmp_path / "c").config.robot == LIBERO
    plain = {**old, "action_prior": "none", "state_dim": 14, "action_dim": 14}
    assert ModelConfig.from_dict(plain).robot is None
    config.write_text(json.dumps({**plain, "action_prior": "demo_track"}))
    with pytest.raises(CheckpointError, match="config.json.*loads as LIBERO's layout, for state_dim 8"):
        load_checkpoint(tmp_path / "c")


def aloha_like_demo(cfg, n: int = 60) -> dict:
    """The right arm reaches out and comes back along the same joint path, its gripper open on the way out and
    closed on the way back (the phases told apart by the gripper alone); the left arm holds still."""
    from contextflow.robots.aloha import LAYOUT as ALOHA

    out = np.concatenate([np.linspace(0.0, 1.0, n // 2), np.linspace(1.0, 0.0, n - n // 2)])
    state = np.zeros((n, 14), np.float32)
    right = ALOHA.arm("right")
    state[:, list(right.joints)] = out[:, None] * np.linspace(0.2, 0.7, 6)[None]
    state[:, right.gripper] = np.where(np.arange(n) < n // 2, 1.0, 0.0)
    demo = make_demo(cfg, np.random.default_rng(0))
    demo["state"] = state
    demo["actions"] = np.roll(state, -1, axis=0)  # a target a step ahead of the state, as a position controller
    demo["actions"][-1] = state[-1]
    return demo


def test_a_prior_on_alohas_joints_replays_the_demos_targets_from_the_aligned_row():
    """A joint robot's prior aligns on its joints and grippers: a state a milliradian off the demo's row r gets the
    demo's joint targets from r on (its last held past the end), and the gripper picks the way out from the way back.
    No tracking back (joint targets already lead to the path). The config still refuses a prior without a layout and
    a layout whose dims are not the model's."""
    from contextflow.robots.aloha import LAYOUT as ALOHA

    dims = {"state_dim": ALOHA.state_dim, "action_dim": ALOHA.action_dim}
    with pytest.raises(ValueError, match="action_prior 'demo_track' .* robot expected, a layout declaring which "
                                         r"state dims those are .*got none \(state_dim 14"):
        get_config("tiny", action_prior="demo_track", **dims)
    with pytest.raises(ValueError, match="robot: robot layout 'libero' state_dim: declares 8, but the model's "
                                         "state_dim is 14"):
        get_config("tiny", action_prior="demo_track", robot=LIBERO, **dims)
    cfg = get_config("tiny", action_prior="demo_track", robot=ALOHA, demo_states=60, demo_actions=60, **dims)
    demo = aloha_like_demo(cfg)
    stats = NormStats.from_data(demo["state"], demo["actions"] + np.random.default_rng(1).normal(0, 0.1, (60, 14)))
    policy = build_policy(cfg, stats, seed=1)
    policy.set_sampling(policy.sampling.replace(correction_scale=0.0))
    h = cfg.action_horizon
    for row in (5, 20, 40, 52):
        obs = {**make_obs(cfg, np.random.default_rng(row)), "state": demo["state"][row] + np.float32(0.001)}
        chunk = policy.sample_actions([obs], [policy.encode_demo(demo)])[0]
        want = demo["actions"][np.minimum(row + np.arange(h), 59)]
        np.testing.assert_allclose(chunk, want, atol=1e-5, rtol=0, err_msg=f"row {row}")


def test_the_server_metadata_reports_the_checkpoints_layout():
    """metadata["robot"]: the bundle's layout, as it reads back over the wire (a map of lists), LIBERO's; ALOHA's
    joint layout for a model trained on ALOHA's data; null for a model that declares none."""
    from contextflow.protocol.codec import packb, unpackb
    from contextflow.server.app import metadata_for
    from contextflow.server.config import ServerConfig
    from contextflow.server.loading import LoadedPolicy

    def meta(policy) -> dict:
        return metadata_for(LoadedPolicy(policy, "trained", "test", "fp32"), ServerConfig()).to_dict()

    robot = meta(load_checkpoint(BUNDLE))["robot"]
    assert robot == unpackb(packb(robot)) and RobotLayout.from_dict(robot) == LIBERO
    assert robot["hand_pos"] == [0, 1, 2] and robot["gripper_action"] == 6
    assert meta(build_policy(get_config("tiny", state_dim=14, action_dim=14), seed=0))["robot"] is None
    from contextflow.robots import layout_from_dict
    from contextflow.robots.aloha import LAYOUT as ALOHA

    joints = meta(build_policy(get_config("tiny", state_dim=14, action_dim=14, robot=ALOHA), seed=0))["robot"]
    assert layout_from_dict(unpackb(packb(joints))) == ALOHA and joints["kind"] == "joints"
    pytest.importorskip("grpc")
    from contextflow.protocol.grpc_wire import metadata_proto

    typed = metadata_proto({"robot": robot}).robot  # gRPC's ServerMetadata types it field by field
    got = {f.name: getattr(typed, f.name) for f in typed.DESCRIPTOR.fields}
    assert {k: list(v) if isinstance(robot[k], list) else v for k, v in got.items()} == robot
    assert not metadata_proto({"robot": None}).HasField("robot")


def test_training_data_gets_the_layout_of_the_robot_it_names():
    """info.json's robot_type names the robot (robots/); its dims are checked, naming the field, the robot and the
    dims it has; data that names no robot (or one not described here) trains without a layout, as before."""
    from contextflow.robots.aloha import LAYOUT as ALOHA
    from contextflow.train.data import dataset_layout

    assert dataset_layout(SimpleNamespace(robot_type="panda"), 8, 7) == LIBERO
    assert dataset_layout(SimpleNamespace(robot_type="aloha"), 14, 14) == ALOHA
    assert dataset_layout(SimpleNamespace(robot_type=None), 8, 7) is None
    assert dataset_layout(SimpleNamespace(robot_type="koch"), 6, 6) is None
    with pytest.raises(ValueError, match=r"dataset robot_type 'panda': robot 'libero' has state_dim 8 and action_dim "
                                         r"7; got state_dim 9 and action_dim 7"):
        dataset_layout(SimpleNamespace(robot_type="panda"), 9, 7)
    with pytest.raises(ValueError, match=r"dataset robot_type 'aloha': robot 'aloha' has state_dim 14"):
        dataset_layout(SimpleNamespace(robot_type="aloha"), 8, 7)


def test_the_drivers_read_their_robot_from_robots():
    from contextflow.robots import aloha as aloha_robot
    from contextflow.sim_clients import aloha, libero

    assert libero.LiberoEnv.robot.layout is LIBERO and libero.LiberoEnv.state_names == libero.PANDA.state_names
    assert (aloha.STATE_DIM, aloha.JOINT_NAMES) == (14, aloha_robot.NAMES)
    assert len(libero.SETTLE_ACTION) == LIBERO.action_dim and libero.SETTLE_ACTION[LIBERO.gripper_action] == -1


@pytest.mark.parametrize("change, match", [
    ({"hand_pos": [0, 1]}, r"hand_pos: expected 3 distinct dims in 0..7"),
    ({"fingers": [2, 6]}, r"fingers: expected dims apart from hand_pos and hand_rot"),
    ({"gripper_action": 1}, r"gripper_action: expected a dim in 0..6 \(action_dim\) apart from hand_action"),
    ({"gripper_closes": 0}, r"gripper_closes: expected 1 or -1"),
    ({"action_m": 0}, r"action_m: expected metres per unit action"),
    ({"wrist": [1]}, r"unknown key 'wrist'"),
])
def test_a_bad_layout_is_refused_naming_the_field(tmp_path, change, match):
    save_checkpoint(build_policy(get_config("tiny", action_prior="demo_path", robot=LIBERO), seed=2), tmp_path / "c")
    config = tmp_path / "c" / "config.json"
    d = json.loads(config.read_text())
    d["robot"].update(change)
    config.write_text(json.dumps(d))
    with pytest.raises(CheckpointError, match=match):
        load_checkpoint(tmp_path / "c")
