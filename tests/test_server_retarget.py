"""A server that retargets (`--retarget localize`, server/retargeting.py): a demo sent with its camera's calibration
is moved to where its object is in each episode's first observation, per session, through the real client."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import ServerProcess
from test_grpc import BothPorts
from test_model_localize import camera, scene

from contextflow.client import ChunkExecutor, ContextFlowClient
from contextflow.protocol import FEATURE_RETARGET, Episode, parse_episode, parse_observation

RED, BLUE = (200, 40, 40), (40, 60, 200)
OBJ, DEST = np.array([0.0, -0.1, 0.92]), np.array([0.05, 0.15, 0.92])
MOVE = np.array([0.06, -0.08, 0.0])
SIDE = 64  # the client's images; the tiny model sees 32 px, so the calibration is resized with them
FINE = 128  # a server that localizes on larger images than its model reads (sampling localize_image_size)


@pytest.fixture(scope="module")
def prior_ckpt(tmp_path_factory):
    """A tiny model with the demo_track prior, served as the prior alone (correction_scale 0: the answer is the
    moved path's, whatever the random weights say) and retargeting."""
    from contextflow.model import build_policy, save_checkpoint
    from contextflow.model.config import get_config
    from contextflow.robots.libero import LAYOUT as LIBERO

    policy = build_policy(get_config("tiny", action_prior="demo_track", robot=LIBERO), seed=5)
    policy.set_sampling(policy.sampling.replace(correction_scale=0.0, retarget="localize"))
    path = tmp_path_factory.mktemp("ckpt") / "retarget"
    save_checkpoint(policy, path)
    return path, policy


@pytest.fixture(scope="module")
def server(prior_ckpt):
    pytest.importorskip("grpc")
    srv = BothPorts(["--ckpt", str(prior_ckpt[0])])
    yield srv
    srv.stop()


def demo(calibrated: bool = True, side: int = SIDE) -> Episode:
    """Reach the object, close, carry to the destination, open: 40 steps in front of a fixed camera."""
    n, k = 40, np.arange(40)
    hand = np.where((k < 15)[:, None], OBJ + [0, 0, 0.1] * (1 - k[:, None] / 15),
                    np.where((k < 22)[:, None], OBJ, DEST + [0, 0, 0.1]))  # grasp at row 15, carry from 22
    state = np.zeros((n, 8), np.float32)
    state[:, :3] = hand
    state[:, 6] = np.where((k >= 15) & (k < 30), 0.01, 0.04)
    actions = np.zeros((n, 7), np.float32)
    actions[:, -1] = np.where((k >= 15) & (k < 30), 1.0, -1.0)
    cam = camera(side)
    frame = scene(cam, [(OBJ, RED), (DEST, BLUE)])
    images = {"image": np.repeat(frame[None], n, 0), "wrist_image": np.zeros((n, side, side, 3), np.uint8)}
    return Episode(images, state, actions, "put the red thing on the blue one",
                   calibration={"image": cam.projection} if calibrated else {})


def observation(moved: np.ndarray, side: int = SIDE) -> dict:
    cam = camera(side)
    return {"images": {"image": scene(cam, [(OBJ + moved, RED), (DEST, BLUE)]),
                       "wrist_image": np.zeros((side, side, 3), np.uint8)},
            "state": np.array([0.0, -0.1, 1.0, 0, 0, 0, 0.04, -0.04], np.float32)}


# How near the truth a correct server is on this scene (today: the object 3.6 mm off MOVE in x, 0.4 mm in y, the
# destination 0.1 mm off still; the served chunk 0.077 off the known move's, in action units), and what the broken
# answers measure against the known move's chunk: the demo unmoved 2.0, moved twice 2.4, the wrong way 3.4, the
# destination moved with the object 0.9, the object 1 cm further off than the estimate 2.0.
ESTIMATE_M = 0.006  # the tiny model sees 32 px: a pixel is about 6 mm on the table here
ACTIONS_TOL = 0.15  # the chunk's worst row and dim, robot action units


def known_move_actions(policy, meta, obs: dict, d_obj, d_dest) -> np.ndarray:
    """The chunk of the demo's path moved by a displacement given here (the scene's truth), not by anything the
    server estimated: correction_scale 0, so the answer is the moved path's alone."""
    from contextflow.model.retarget import retargeted
    from contextflow.robots.libero import LAYOUT as LIBERO

    wire = parse_episode(demo().to_wire(), meta)
    cache = policy.encode_demo(wire.to_wire())
    if d_obj is not None:
        cache = retargeted(cache, np.asarray(d_obj, float), np.asarray(d_dest, float), policy.norm_stats, LIBERO)
    return policy.sample_actions([parse_observation(obs, meta).to_model(wire.prompt)], [cache])[0]


def test_the_first_observation_of_an_episode_is_localized_and_answered_with_the_moved_path(server, prior_ckpt):
    """The scene's truth is built by hand: the red object moved by MOVE since the demo, the blue destination did
    not. The reply's estimate is within ESTIMATE_M of that, and the served chunk is the chunk of the demo's path
    moved by MOVE itself (within ACTIONS_TOL: what the estimate's few mm move it), far from the unmoved demo's."""
    _, policy = prior_ckpt
    with ContextFlowClient(server.url) as client:
        assert FEATURE_RETARGET in client.metadata["features"]
        assert client.metadata["sampling"]["retarget"] == "localize"
        client.set_demo(demo())
        obs = observation(MOVE)
        actions = client.infer({**obs, "episode_start": True})
        found = client.last_reply["retarget"]
        assert np.abs(np.array(found["object_m"]) - MOVE).max() < ESTIMATE_M, found
        assert np.abs(np.array(found["destination_m"])).max() < ESTIMATE_M, found
        meta = client.meta
        truth = known_move_actions(policy, meta, obs, MOVE, np.zeros(3))
        unmoved = known_move_actions(policy, meta, obs, None, None)
        assert np.abs(actions - truth).max() < ACTIONS_TOL, (actions[:3], truth[:3])
        assert np.abs(truth - unmoved).max() > 10 * ACTIONS_TOL  # the known move changes the answer that much

        # later observations of the episode keep that path, with no new estimate, even if the scene changes
        again = client.infer(observation(np.zeros(3)))
        assert "retarget" not in client.last_reply
        np.testing.assert_allclose(again, actions, atol=1e-5)
        # the next episode (the executor marks its first observation) is localized anew: nothing moved now
        executor = ChunkExecutor(client, replan_every=5)
        executor.reset()
        executor.step(observation(np.zeros(3)))
        assert np.abs(np.array(client.last_reply["retarget"]["object_m"])).max() < ESTIMATE_M
        served = client.infer(observation(np.zeros(3)))
        assert np.abs(served - unmoved).max() < ACTIONS_TOL, (served[:3], unmoved[:3])


def test_a_demo_without_calibration_is_served_as_shown(server):
    with ContextFlowClient(server.url) as client:
        client.set_demo(demo(calibrated=False))
        client.infer({**observation(MOVE), "episode_start": True})
        assert "retarget" not in client.last_reply


def test_a_bad_calibration_is_refused_naming_the_field(server):
    with ContextFlowClient(server.url) as client:
        bad = demo()
        bad.calibration = {"image": np.zeros((3, 3))}
        with pytest.raises(Exception, match=r"demo\.calibration\.image") as err:
            client.set_demo(bad)
        assert "[3, 4]" in str(err.value)
        with pytest.raises(Exception, match=r"unknown camera 'side'"):
            client.set_demo(Episode(bad.images, bad.state, bad.actions, calibration={"side": np.eye(3, 4)}))
        with pytest.raises(Exception, match="episode_start"):
            client.infer({**observation(MOVE), "episode_start": "yes"})
        client.set_demo(demo())  # the session goes on
        assert client.infer(observation(MOVE)).shape == (50, 7)


def test_grpc_carries_the_calibration_the_start_and_the_estimate(server):
    """The same exchange over grpc:// (Episode.calibration, Observation.episode_start, InferReply.retarget)."""
    with ContextFlowClient(server.url) as ws, ContextFlowClient(server.grpc_url) as rpc:
        for client in (ws, rpc):
            client.set_demo(demo())
            client.infer({**observation(MOVE), "episode_start": True}, seed=3)
        for key in ("object_m", "destination_m"):
            assert len(rpc.last_reply["retarget"][key]) == 3
            np.testing.assert_allclose(rpc.last_reply["retarget"][key], ws.last_reply["retarget"][key], atol=1e-12)


def test_serve_flags_override_the_checkpoints_sampling_and_the_metadata_says_so(prior_ckpt):
    srv = ServerProcess(["--ckpt", str(prior_ckpt[0]), "--retarget", "off", "--correction-scale", "0.25",
                         "--flow-steps", "3"])
    try:
        with ContextFlowClient(srv.url) as client:
            md = client.metadata
        assert md["sampling"]["retarget"] == "off" and md["sampling"]["correction_scale"] == 0.25
        assert md["flow_steps"] == md["sampling"]["flow_steps"] == 3
        assert FEATURE_RETARGET not in md["features"]
    finally:
        srv.stop()


def test_serve_sampling_sets_any_setting_and_names_a_bad_one(prior_ckpt, fine_server):
    import subprocess
    import sys

    with ContextFlowClient(fine_server.url) as client:
        assert client.metadata["sampling"]["localize_image_size"] == [FINE, FINE]
        assert client.meta.localize_size == (FINE, FINE)
    for item, says in (("localize_image_size=[0,128]", "localize_image_size: expected [height, width]"),
                       ("dwell=0", "unknown key 'dwell'"), ("prior_dwell_m", "expected KEY=JSON")):
        out = subprocess.run([sys.executable, "-m", "contextflow.server.cli", "--ckpt", str(prior_ckpt[0]), "--port",
                              "0", "--sampling", item], capture_output=True, text=True, timeout=120)
        assert out.returncode != 0 and says in out.stderr, (item, out.stderr[-500:])


def test_retargeting_a_model_without_a_prior_is_refused_at_start(tiny_ckpt):
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-m", "contextflow.server.cli", "--ckpt", str(tiny_ckpt), "--port", "0",
                          "--retarget", "localize"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 2
    assert "need a model with an action_prior" in out.stderr


def behind(projection: np.ndarray, size: int = SIDE) -> np.ndarray:
    """The test camera turned half round about its own vertical axis (x and z reversed, K F K^-1 P): still a
    pinhole, but looking away from the table, so the demo's grasp point is behind it. The point still projects to a
    pixel in the image (mirrored), so only the depth's sign tells."""
    f = 0.5 * size / np.tan(np.radians(22.5))  # camera()'s intrinsics
    k = np.array([[f, 0, size / 2], [0, f, size / 2], [0, 0, 1]])
    return k @ np.diag([-1.0, 1.0, -1.0]) @ np.linalg.inv(k) @ projection


@pytest.mark.parametrize("what", ["all zeros", "rank 2", "rank 1", "grasp behind the camera", "negative w"])
def test_a_degenerate_calibration_is_refused_at_set_demo_and_the_session_goes_on(server, what):
    """A finite projection that cannot see the demo's grasp point: refused as invalid_field naming the camera's
    calibration, at set_demo; the session then serves a good demo, and no request ever failed as `internal`."""
    p = camera(SIDE).projection
    bad = {"all zeros": np.zeros((3, 4)),
           "rank 2": np.vstack([p[:2], p[0] + p[1]]),
           "rank 1": np.outer([1.0, 2.0, 3.0], p[0]),
           "grasp behind the camera": behind(p),
           "negative w": -p}[what]  # the same pixels, but w is the depth (docs/PROTOCOL.md §5.2): "behind"
    internal = server.metric('contextflow_errors_total{code="internal"}')
    with ContextFlowClient(server.url) as client:
        episode = demo()
        episode.calibration = {"image": bad}
        with pytest.raises(Exception, match=r"demo\.calibration\.image") as err:
            client.set_demo(episode)
        assert getattr(err.value, "code", None) == "invalid_field", err.value
        client.set_demo(demo())  # the session goes on
        assert client.infer({**observation(MOVE), "episode_start": True}).shape == (50, 7)
        assert np.linalg.norm(np.array(client.last_reply["retarget"]["object_m"])[:2] - MOVE[:2]) < 0.02
    assert server.metric('contextflow_errors_total{code="internal"}') == internal == 0, server.log()[-3000:]


def test_a_calibration_at_another_positive_scale_is_the_same_camera(server):
    """2.5 P is the camera P (the same pixels, w still the depth up to scale): accepted and localized alike."""
    with ContextFlowClient(server.url) as client:
        episode = demo()
        episode.calibration = {"image": 2.5 * camera(SIDE).projection}
        client.set_demo(episode)
        client.infer({**observation(MOVE), "episode_start": True})
        assert np.linalg.norm(np.array(client.last_reply["retarget"]["object_m"])[:2] - MOVE[:2]) < 0.02


@pytest.fixture(scope="module")
def fine_server(prior_ckpt):
    """The same checkpoint localizing on FINE px images while the model reads 32 px (a sampling.json setting, set
    here by the serve flag)."""
    srv = ServerProcess(["--ckpt", str(prior_ckpt[0]), "--sampling", f"localize_image_size=[{FINE},{FINE}]"])
    yield srv
    srv.stop()


def test_a_server_localizing_on_larger_images_is_sent_them_and_finds_the_object_finer(server, fine_server):
    """With localize_image_size 128 the client sends the demo's calibrated camera and each episode's first
    observation at 128 px (the model still reads 32): on the same 128 px scene the estimate is finer than the
    server's that localizes on the model's 32 px (here 1.4 mm off against 5.1; 3.0 when the client sends the
    observation at the model's size)."""
    errors = {}
    for name, srv in (("model size", server), ("localize size", fine_server)):
        with ContextFlowClient(srv.url) as client:
            client.set_demo(demo(side=FINE))
            client.infer({**observation(MOVE, side=FINE), "episode_start": True})
            found = np.array(client.last_reply["retarget"]["object_m"])
            errors[name] = float(np.abs(found - MOVE).max())
    assert fine_server.metric("contextflow_retarget_total") == 1
    assert errors["localize size"] < 0.5 * errors["model size"], errors
