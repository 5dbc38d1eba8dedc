"""The demo-path action prior (model/prior.py, `ModelConfig.action_prior="demo_path"`): the prior is the demo's own
actions from the demo row nearest the robot (the fingers tell the phases apart), the served chunk is the head's
sample plus it, training targets the chunk minus it, the cached, uncached and guided (RTC) samplers agree on it, and
an --init checkpoint extends to it without new weights."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import ServerProcess, expected_actions
from test_model_common import make_demo, make_obs

from contextflow.model import build_policy, get_config, load_checkpoint, save_checkpoint
from contextflow.model.checkpoint import extend_policy
from contextflow.model.normalize import NormStats
from contextflow.robots.libero import LAYOUT as LIBERO
from contextflow.model.prior import demo_path, prior_chunk
from contextflow.protocol import Episode
from contextflow.train.extend import extensions

pytestmark = pytest.mark.usefixtures("one_torch_thread")
H = get_config("tiny").action_horizon


def libero_like_demo(cfg, rng, n: int = 40) -> dict:
    """A hand that descends with open fingers, closes, and rises back along the same line: the descent and the
    rise pass the same positions, told apart only by the fingers (state: xyz, axis-angle, two fingers)."""
    z = np.concatenate([np.linspace(0.3, 0.1, n // 2), np.linspace(0.1, 0.3, n - n // 2)])
    fingers = np.where(np.arange(n) < n // 2, 0.04, 0.0)
    state = np.zeros((n, cfg.state_dim), np.float32)
    state[:, 2], state[:, 6], state[:, 7] = z, fingers, -fingers
    demo = make_demo(cfg, rng)
    demo["state"], demo["actions"] = state, rng.normal(size=(n, cfg.action_dim)).astype(np.float32)
    return demo


def stats_for(cfg) -> NormStats:
    rng = np.random.default_rng(0)
    return NormStats.from_data(rng.normal(0, 0.1, (200, cfg.state_dim)).astype(np.float32),
                               rng.normal(size=(200, cfg.action_dim)).astype(np.float32))


def prior_of(policy, demo: dict, state: np.ndarray, track: bool = False) -> np.ndarray:
    db = policy.collator.demos([demo])
    path = demo_path(db.state, db.state_mask, db.actions, db.action_mask, policy.norm_stats, policy.config.robot)
    now = policy.collator.observations([{**make_obs(policy.config, np.random.default_rng(1)), "state": state}]).state
    return prior_chunk(path, now, policy.norm_stats, H, track, layout=policy.config.robot)[
        0, :, : policy.config.action_dim].numpy()


def test_prior_is_the_demos_actions_from_the_nearest_row_and_the_fingers_pick_the_phase():
    cfg = get_config("tiny", action_prior="demo_path", robot=LIBERO)
    policy = build_policy(cfg, stats_for(cfg))
    demo = libero_like_demo(cfg, np.random.default_rng(2))
    acts = policy.norm_stats.normalize_actions(demo["actions"])
    n = len(acts)
    for row in (3, 14, 27):  # going down (open), coming up (closed)
        state = demo["state"][row] + np.float32(0.001)  # a mm off the demo's path
        want = acts[np.minimum(row + np.arange(H), n - 1)]  # past the demo's end: its last action held
        np.testing.assert_allclose(prior_of(policy, demo, state), want, atol=1e-6)
    up = demo["state"][12].copy()  # on the way down at z(12), but with closed fingers: the rise's row at that z
    up[6:8] = 0.0
    np.testing.assert_allclose(prior_of(policy, demo, up)[0], acts[n - 1 - 12], atol=1e-6)


def test_a_demo_that_first_turns_the_hand_in_place_is_aligned_from_its_start():
    """LIBERO's expert first turns the hand about its own axis without moving it (session 12: skipping that turn
    cost the bowl tasks): the rotation, not just the position, decides the row, across the axis-angle's wrap at pi."""
    cfg = get_config("tiny", action_prior="demo_path", robot=LIBERO)
    policy = build_policy(cfg, stats_for(cfg))
    demo = libero_like_demo(cfg, np.random.default_rng(2))
    turn = np.linspace(np.pi, np.pi - 0.5, 10)  # about x, from the wrap at pi
    demo["state"][:10, 3] = turn
    demo["state"][:10, 2] = demo["state"][10, 2] + np.linspace(0.002, 0.0, 10)  # (almost) in place
    demo["state"][10:, 3] = turn[-1]
    acts = policy.norm_stats.normalize_actions(demo["actions"])
    start = demo["state"][9].copy()  # where the turn ends, 2 mm from where it starts: position alone says row 9
    start[3] = -np.pi + 0.01  # but turned as at row 0, written on the other side of the wrap
    np.testing.assert_allclose(prior_of(policy, demo, start)[0], acts[0], atol=1e-6)
    np.testing.assert_allclose(prior_of(policy, demo, demo["state"][6])[0], acts[6], atol=1e-6)


def test_demo_track_adds_the_way_back_to_the_aligned_row_over_the_first_rows():
    cfg = get_config("tiny", action_prior="demo_track", robot=LIBERO)
    policy = build_policy(cfg, stats_for(cfg))
    demo = libero_like_demo(cfg, np.random.default_rng(2))
    state = demo["state"][8].copy()
    state[0] += 0.02  # 2 cm beside the path: row 8 is still the nearest
    diff = prior_of(policy, demo, state, track=True) - prior_of(policy, demo, state)
    want = np.zeros_like(diff)
    n = LIBERO.track_rows
    want[:n, 0] = -0.02 / LIBERO.action_m / n / (policy.norm_stats.action_std[0] + 1e-6)
    np.testing.assert_allclose(diff, want, atol=1e-5)


def test_state_rows_map_to_action_rows_in_proportion():
    cfg = get_config("tiny", action_prior="demo_path", robot=LIBERO, demo_states=20, demo_actions=40)
    policy = build_policy(cfg, stats_for(cfg))
    demo = libero_like_demo(cfg, np.random.default_rng(3), n=40)
    demo["state"] = demo["state"][np.linspace(0, 39, 20).astype(int)]  # subsampled as DemoSpec would
    acts = policy.norm_stats.normalize_actions(demo["actions"])
    start = round(5 * 39 / 19)
    np.testing.assert_allclose(prior_of(policy, demo, demo["state"][5])[0], acts[start], atol=1e-6)


def scaled(policy, scale: float):
    """`policy`, sampling with the learned correction weighted by `scale` (a sampling.json setting)."""
    policy.set_sampling(policy.sampling.replace(correction_scale=scale))
    return policy


def pair(seed: int = 4):
    """The same weights without and with the prior (it adds no layer)."""
    plain = build_policy(get_config("tiny", robot=LIBERO), stats_for(get_config("tiny")), seed=seed)
    return plain, extend_policy(plain, action_prior="demo_path")


def test_served_chunk_is_the_heads_sample_plus_the_prior_cached_or_not():
    plain, prior = pair()
    cfg, rng = prior.config, np.random.default_rng(5)
    demo = libero_like_demo(cfg, rng)
    obs = {**make_obs(cfg, rng), "state": demo["state"][9]}
    noise = plain.make_noise([7])
    base = plain.sample_actions([obs], [plain.encode_demo(demo)], noise=noise)[0]
    cached = prior.sample_actions([obs], [prior.encode_demo(demo)], noise=noise)[0]
    fresh = prior.sample_actions_uncached([obs], [demo], noise=noise)[0]
    np.testing.assert_allclose(cached, fresh, atol=1e-5, rtol=0)
    shift = prior_of(prior, demo, demo["state"][9]) * (prior.norm_stats.action_std + 1e-6)
    np.testing.assert_allclose(cached - base, shift, atol=1e-4, rtol=0)
    assert prior.encode_demo(demo).nbytes > plain.encode_demo(demo).nbytes  # the session keeps the path


def test_training_targets_the_chunk_minus_the_prior():
    plain, prior = pair()
    cfg, rng = prior.config, np.random.default_rng(6)
    demo = libero_like_demo(cfg, rng)
    obs = {**make_obs(cfg, rng), "state": demo["state"][4]}
    chunk = rng.normal(size=(H, cfg.action_dim)).astype(np.float32)
    stats = prior.norm_stats
    residual = stats.unnormalize_actions(stats.normalize_actions(chunk) - prior_of(prior, demo, obs["state"]))
    torch.manual_seed(0)
    with_prior = prior.compute_loss(prior.collator.training([obs], [chunk], [demo]))
    torch.manual_seed(0)
    without = plain.compute_loss(plain.collator.training([obs], [residual], [demo]))
    torch.testing.assert_close(with_prior["loss"], without["loss"], atol=1e-5, rtol=1e-5)


def test_guided_sampling_follows_the_previous_chunk_in_robot_units():
    """RTC's target is the previous chunk in robot units, so with a prior the guidance runs relative to it."""
    _, prior = pair()
    cfg, rng = prior.config, np.random.default_rng(8)
    demo = libero_like_demo(cfg, rng)
    obs = {**make_obs(cfg, rng), "state": demo["state"][2]}
    cache = prior.encode_demo(demo)
    sample = lambda seed, rtc=None: prior.sample_actions([obs], [cache], noise=prior.make_noise([seed]),  # noqa: E731
                                                         rtc=rtc)[0]
    prev, plain = sample(11), sample(12)
    guided = sample(12, [{"prev_actions": prev, "delay": 25, "horizon": 25}])
    assert np.abs(guided[:25] - prev[:25]).mean() < 0.25 * np.abs(plain[:25] - prev[:25]).mean()


@pytest.mark.parametrize("scale", [0.0, 0.5, 1.0])
def test_rtc_follows_the_previous_chunk_at_every_correction_scale(scale):
    """With demo_track the prior re-aligns and tracks anew at every chunk, so it alone jumps at a switch; guiding
    the flow cannot move it. The prior follows the frozen prefix instead (rtc.py Guidance.inpaint) and the head is
    guided toward what is left: the frozen rows follow the previous chunk at every scale (at 0 exactly, and the rows
    past the overlap are the plain prior's), and zero prefix weights are plain sampling bit for bit."""
    plain, _ = pair()
    p = scaled(extend_policy(plain, action_prior="demo_track"), scale)
    cfg, rng = p.config, np.random.default_rng(12)
    demo = libero_like_demo(cfg, rng)
    cache = p.encode_demo(demo)
    now = {**make_obs(cfg, rng), "state": demo["state"][3] + 0.01}  # off the path: the prior tracks back
    later = {**now, "state": demo["state"][6] + 0.01}
    sample = lambda obs, seed, rtc=None: p.sample_actions([obs], [cache], noise=p.make_noise([seed]),  # noqa: E731
                                                          rtc=rtc)[0]
    prev = sample(now, 1)[5:]  # the previous chunk's rest after 5 steps
    unguided = sample(later, 2)
    guided = sample(later, 2, [{"prev_actions": prev, "delay": 4, "horizon": 5}])
    off = lambda chunk: np.abs(chunk[:4] - prev[:4]).mean()  # noqa: E731
    assert off(guided) <= 0.5 * off(unguided) and off(unguided) > 0.01
    if scale == 0:
        np.testing.assert_allclose(guided[:4], prev[:4], atol=1e-6, rtol=0)
        np.testing.assert_array_equal(guided[H - 5:], unguided[H - 5:])
    free = [{"prev_actions": prev, "delay": 0, "horizon": H}]  # every weight 0
    np.testing.assert_array_equal(sample(later, 2, free), unguided)


def test_the_prior_round_trips_and_extends_an_init_checkpoint(tmp_path):
    plain, prior = pair()
    assert extensions(plain.config, {"action_prior": "demo_path"}) == {"action_prior": "demo_path"}
    save_checkpoint(prior, tmp_path / "ckpt")
    loaded = load_checkpoint(tmp_path / "ckpt")
    assert loaded.config.action_prior == "demo_path"
    rng = np.random.default_rng(9)
    demo, obs = libero_like_demo(prior.config, rng), make_obs(prior.config, rng)
    noise = prior.make_noise([1])
    np.testing.assert_array_equal(loaded.sample_actions([obs], [loaded.encode_demo(demo)], noise=noise),
                                  prior.sample_actions([obs], [prior.encode_demo(demo)], noise=noise))


def test_a_served_prior_model_answers_each_session_from_its_own_demo(tmp_path):
    """A real contextflow-serve with a demo_path checkpoint: each session's cached path gives the in-process answer,
    and two sessions at the same state but with different demos get different priors."""
    from contextflow.client import ContextFlowClient
    from contextflow.server.app import metadata_for
    from contextflow.server.config import ServerConfig
    from contextflow.server.loading import LoadedPolicy

    _, prior = pair()
    save_checkpoint(prior, tmp_path / "ckpt")
    meta = metadata_for(LoadedPolicy(prior, "trained", "prior test checkpoint", "fp32"), ServerConfig())
    rng = np.random.default_rng(10)
    demos = [libero_like_demo(prior.config, rng) for _ in range(2)]
    episodes = [Episode(images={c: np.repeat(d["images"][c][:1], len(d["state"]), 0) for c in d["images"]},
                        state=d["state"], actions=d["actions"], prompt=d["prompt"]) for d in demos]
    obs = {**make_obs(prior.config, rng), "state": demos[0]["state"][6]}
    srv = ServerProcess(["--ckpt", str(tmp_path / "ckpt")])
    try:
        got = []
        for ep in episodes:
            with ContextFlowClient(srv.url) as client:
                client.set_demo(ep)
                got.append(client.infer(obs, seed=3))
    finally:
        srv.stop()
    for ep, answer in zip(episodes, got):
        np.testing.assert_allclose(answer, expected_actions(prior, meta, ep, obs, 3), atol=1e-5)
    assert np.abs(got[0] - got[1]).max() > 0.1  # same weights, state and noise: the demos' actions differ


def test_the_config_refuses_an_unknown_prior_and_a_state_without_the_aligned_dims():
    with pytest.raises(ValueError, match="action_prior must be"):
        get_config("tiny", action_prior="replay")
    with pytest.raises(ValueError, match="robot layout 'libero' state_dim: declares 8, but the model's state_dim is 6"):
        get_config("tiny", action_prior="demo_path", robot=LIBERO, state_dim=6)
    with pytest.raises(ValueError, match="text_only' sees no demo"):  # the ablation without a demo stays without it
        get_config("tiny", action_prior="demo_path", robot=LIBERO, variant="text_only")


def test_correction_scale_weights_the_heads_sample_and_rtc_still_follows_the_previous_chunk():
    """correction_scale s serves prior + s * correction (0: the prior alone, the head not run); RTC's target is
    still the previous chunk in robot units, so the guidance asks the head for what the prior (moved onto the frozen
    prefix) leaves of it, divided by s."""
    _, prior = pair()
    cfg, rng = prior.config, np.random.default_rng(10)
    demo = libero_like_demo(cfg, rng)
    obs = {**make_obs(cfg, rng), "state": demo["state"][3]}
    served = {}
    for s in (1.0, 0.5, 0.0):
        p = scaled(extend_policy(prior), s)
        served[s] = p.sample_actions([obs], [p.encode_demo(demo)], noise=p.make_noise([3]))[0]
    stats = prior.norm_stats
    np.testing.assert_allclose(served[0.0], stats.unnormalize_actions(prior_of(prior, demo, obs["state"])),
                               atol=1e-5, rtol=0)
    np.testing.assert_allclose(served[0.5], (served[0.0] + served[1.0]) / 2, atol=1e-5, rtol=0)
    half = scaled(extend_policy(prior), 0.5)
    cache = half.encode_demo(demo)
    sample = lambda seed, rtc=None: half.sample_actions([obs], [cache], noise=half.make_noise([seed]),  # noqa: E731
                                                        rtc=rtc)[0]
    prev, plain = served[1.0], sample(12)
    guided = sample(12, [{"prev_actions": prev, "delay": 25, "horizon": 25}])
    assert np.abs(guided[:25] - prev[:25]).mean() < 0.25 * np.abs(plain[:25] - prev[:25]).mean()
    with pytest.raises(ValueError, match="need a model with an action_prior"):
        scaled(build_policy("tiny", seed=1), 0.5)  # no prior: nothing to weigh
    with pytest.raises(ValueError, match=r"correction_scale: expected a number in \[0, 1\]"):
        scaled(half, 1.5)
