"""Real-time chunking: the guided sampler (prefix followed, zero weights = plain sampling bit for bit, batched =
unbatched, padded dims untouched), the wire fields and their refusals, the metadata feature, and ChunkExecutor's
async/rtc modes against a real server with injected latency (no gap, no repeated step, splice at the measured delay),
and the bundled checkpoint's action prior followed through the wire at every correction scale.
"""

from __future__ import annotations

import asyncio
import importlib
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import ServerProcess, infer_together, make_episode, make_obs
from websockets.sync.client import connect

from contextflow.client import AsyncContextFlowClient, ChunkExecutor, ContextFlowClient, InvalidRequestError
from contextflow.model import build_policy, get_config, load_checkpoint, save_checkpoint
from contextflow.model.rtc import guidance_weight, prefix_weights
from contextflow.protocol import ValidationError, packb, parse_episode, parse_observation, unpackb
from contextflow.server.app import metadata_for
from contextflow.server.config import ServerConfig
from contextflow.server.loading import LoadedPolicy

ROOT = Path(__file__).resolve().parents[1]
H = 50
PREFIX_TOL = 0.05  # mean |guided - prev| over the frozen rows (robot units); plain sampling is several times off


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def trained_ckpt(tmp_path_factory):
    """A tiny model trained for a few seconds on a synthetic LeRobot dataset (smooth, demo-dependent chunks)."""
    pytest.importorskip("pyarrow")
    from train_fixtures import make_episodes, write_lerobot

    from contextflow.train.recipes import get_recipe
    from contextflow.train.trainer import Trainer

    root = tmp_path_factory.mktemp("rtc")
    data = write_lerobot(root / "ds", make_episodes(tasks=2, per_task=2, length=60), version="v3.0")
    cfg = get_recipe("tiny", steps=60, batch_size=8, warmup_steps=5, log_every=10, save_every=60,
                     samples_per_demo=2, lr=2e-3)
    Trainer(data, root / "ckpt", cfg, split="none", progress=False).train()
    return root / "ckpt"


@pytest.fixture(scope="module")
def policy(trained_ckpt):
    return load_checkpoint(trained_ckpt)


@pytest.fixture(scope="module")
def rtc_meta(policy):
    return metadata_for(LoadedPolicy(policy, "trained", "rtc test checkpoint", "fp32"), ServerConfig())


@pytest.fixture(scope="module")
def inputs(policy, rtc_meta):
    """(demo cache, two model observations) the way the server prepares them."""
    demo = parse_episode(make_episode(rtc_meta, seed=3).to_wire(), rtc_meta)
    obs = [parse_observation(make_obs(rtc_meta, i), rtc_meta).to_model(demo.prompt) for i in range(2)]
    return policy.encode_demo(demo.to_wire()), obs


def sample(policy, obs, cache, seeds, rtc=None):
    return policy.sample_actions(obs, [cache] * len(obs), noise=policy.make_noise(seeds), rtc=rtc)


# ---------------------------------------------------------------- the schedule


def test_prefix_weights_follow_the_reference_schedule():
    w = prefix_weights(delay=3, horizon=10, rows=H, chunk=H)
    assert w[:3].tolist() == [1.0] * 3 and (w[H - 10:] == 0).all()
    assert (np.diff(w[2:H - 9]) < 0).all()  # decays over the overlap
    lin = np.clip((3 - 1 - 5) / (H - 10 - 3 + 1) + 1, 0, 1)  # kinetix get_prefix_weights("exp") at i = 5
    assert w[5] == pytest.approx(lin * np.expm1(lin) / (np.e - 1), rel=1e-6)
    assert (prefix_weights(3, 10, rows=20, chunk=H)[20:] == 0).all()  # no previous row: no guidance
    assert prefix_weights(25, 25, H, H).tolist() == [1.0] * 25 + [0.0] * 25
    assert not prefix_weights(0, H, H, H).any()


def test_guidance_weight_is_clipped_at_beta():
    s, beta = torch.tensor([0.0, 0.5, 0.9]), torch.full((3,), 5.0)
    got = guidance_weight(s, beta).tolist()
    assert got[0] == 5.0 and got[1] == pytest.approx(2.0)  # c = 1, inv_r2 = 2
    assert got[2] == 5.0  # c * inv_r2 = 0.111 * 82 > 5


# ---------------------------------------------------------------- the guided sampler


@pytest.mark.parametrize("jacobian", [True, False])
def test_guided_chunk_follows_the_prefix_plain_sampling_misses(policy, inputs, jacobian):
    cache, obs = inputs
    prev = sample(policy, obs[:1], cache, [11])[0]
    plain = sample(policy, obs[:1], cache, [12])[0]
    d = 25  # delay = horizon = 25: weight 1 on rows 0..24, 0 after
    guided = sample(policy, obs[:1], cache, [12], rtc=[{"prev_actions": prev, "delay": d, "horizon": d,
                                                        "jacobian": jacobian}])[0]
    assert np.abs(guided[:d] - prev[:d]).mean() < PREFIX_TOL < np.abs(plain[:d] - prev[:d]).mean()


def test_zero_weights_give_plain_sampling_bit_for_bit(policy, inputs):
    cache, obs = inputs
    plain = sample(policy, obs, cache, [1, 2])
    prev = sample(policy, obs[:1], cache, [9])[0]
    free = {"prev_actions": prev, "delay": 0, "horizon": H}  # end = H - s = 0: every weight is 0
    assert np.array_equal(sample(policy, obs, cache, [1, 2], rtc=[free, free]), plain)
    # a plain request batched with a guided one: its row is what the plain sampler gives
    mixed = sample(policy, obs, cache, [1, 2], rtc=[None, {"prev_actions": prev, "delay": 5, "horizon": 5}])
    assert np.array_equal(mixed[0], plain[0])
    assert np.abs(mixed[1] - plain[1]).max() > 1e-3


def test_batched_rtc_equals_unbatched(policy, inputs):
    cache, obs = inputs
    prev = sample(policy, obs, cache, [5, 6])
    rtc = [{"prev_actions": prev[0][10:], "delay": 4, "horizon": 10},
           {"prev_actions": prev[1][5:40], "delay": 2, "horizon": 15, "jacobian": False, "beta": 3.0}]
    together = sample(policy, obs, cache, [7, 8], rtc=rtc)
    for i in range(2):
        alone = sample(policy, obs[i:i + 1], cache, [7 + i], rtc=[rtc[i]])[0]
        np.testing.assert_allclose(together[i], alone, atol=1e-5)


def test_padded_action_dims_stay_zero_under_guidance(policy, inputs):
    cache, obs = inputs
    c = policy.config
    assert c.pad_dim > c.action_dim
    prev = sample(policy, obs[:1], cache, [3])[0]
    with torch.no_grad():
        batch = policy.collator.observations(obs[:1]).to(policy.device)
        kv = policy._prefix(batch, cache)
        x = policy._sample(kv, policy.make_noise([4]), [{"prev_actions": prev, "delay": 10, "horizon": 10}])
    assert (x[..., c.action_dim:] == 0).all()


def test_rtc_needs_the_flow_head(inputs):
    l1 = build_policy(get_config("tiny", head="l1"), seed=0)
    assert not l1.supports_rtc
    meta = metadata_for(LoadedPolicy(l1, "random", "l1", "fp32"), ServerConfig())
    assert "rtc" not in meta.extra["features"]
    cache = l1.encode_demo(parse_episode(make_episode(meta, seed=3).to_wire(), meta).to_wire())
    obs = [parse_observation(make_obs(meta, 0), meta).to_model("")]
    with pytest.raises(ValueError, match="flow head"):
        l1.sample_actions(obs, [cache], rtc=[{"prev_actions": np.zeros((5, 7)), "delay": 1, "horizon": 1}])
    with pytest.raises(ValidationError) as info:
        parse_observation({**make_obs(meta, 0), "rtc": {"prev_actions": np.zeros((5, 7)), "delay": 1,
                                                        "horizon": 1}}, meta)
    assert info.value.field == "rtc" and "features" in info.value.message


# ---------------------------------------------------------------- the wire fields

GOOD = {"prev_actions": np.zeros((20, 7), np.float32), "delay": 3, "horizon": 30}
NAN = np.zeros((20, 7), np.float32)
NAN[3, 2] = np.nan


@pytest.mark.parametrize("change, field", [
    ({"prev_actions": np.zeros((20, 6), np.float32)}, "rtc.prev_actions"),
    ({"prev_actions": np.zeros((H + 1, 7), np.float32)}, "rtc.prev_actions"),
    ({"prev_actions": np.zeros((0, 7), np.float32)}, "rtc.prev_actions"),
    ({"prev_actions": np.zeros(7, np.float32)}, "rtc.prev_actions"),
    ({"prev_actions": NAN}, "rtc.prev_actions"),
    ({"delay": 31}, "rtc.delay"),
    ({"delay": -1}, "rtc.delay"),
    ({"delay": 2.0}, "rtc.delay"),
    ({"delay": True}, "rtc.delay"),
    ({"horizon": H + 1}, "rtc.horizon"),
    ({"beta": 0.0}, "rtc.beta"),
    ({"beta": float("inf")}, "rtc.beta"),
    ({"jacobian": 1}, "rtc.jacobian"),
])
def test_bad_rtc_fields_are_refused_by_name(meta, change, field):
    with pytest.raises(ValidationError) as info:
        parse_observation({**make_obs(meta, 0), "rtc": {**GOOD, **change}}, meta)
    assert info.value.field == field and info.value.code == "invalid_field"


def test_rtc_fields_parse_and_keep_robot_units(meta):
    prev = np.arange(140, dtype=np.float64).reshape(20, 7) / 10  # float64 (or lists) become float32
    obs = parse_observation({**make_obs(meta, 0), "rtc": {**GOOD, "prev_actions": prev, "beta": 2,
                                                          "jacobian": False}}, meta)
    assert obs.rtc.prev_actions.dtype == np.float32 and np.allclose(obs.rtc.prev_actions, prev)
    assert (obs.rtc.delay, obs.rtc.horizon, obs.rtc.beta, obs.rtc.jacobian) == (3, 30, 2.0, False)
    assert parse_observation(make_obs(meta, 0), meta).rtc is None
    with pytest.raises(ValidationError) as info:  # missing key under {"op": "infer"}: prefixed field
        from contextflow.protocol import parse_request

        parse_request({"op": "infer", "obs": {**make_obs(meta, 0), "rtc": {"delay": 1, "horizon": 2}}}, meta)
    assert (info.value.code, info.value.field) == ("missing_field", "obs.rtc.prev_actions")


# ---------------------------------------------------------------- the server


@pytest.fixture(scope="module")
def server(trained_ckpt):
    srv = ServerProcess(["--ckpt", str(trained_ckpt), "--batch-window-ms", "20"])
    yield srv
    srv.stop()


def in_process(policy, meta, episode, obs, seed, rtc=None):
    demo = parse_episode(episode.to_wire(), meta)
    o = parse_observation(obs, meta).to_model(demo.prompt)
    return sample(policy, [o], policy.encode_demo(demo.to_wire()), [seed], rtc=None if rtc is None else [rtc])[0]


def test_server_says_it_supports_rtc_and_answers_like_the_model(server, policy, rtc_meta):
    ep, obs = make_episode(rtc_meta, seed=4), make_obs(rtc_meta, 0)
    with ContextFlowClient(server.url) as client:
        assert "rtc" in client.metadata["features"]
        client.set_demo(ep)
        prev = client.infer(obs, seed=1)[7:]
        rtc = {"prev_actions": prev, "delay": 5, "horizon": 7}
        got = client.infer(obs, seed=2, rtc=rtc)
    np.testing.assert_allclose(got, in_process(policy, rtc_meta, ep, obs, 2, rtc), atol=1e-5)
    assert np.abs(got[:5] - prev[:5]).mean() < PREFIX_TOL


def test_rtc_and_plain_requests_batch_together(server, rtc_meta):
    n = 4
    clients = [ContextFlowClient(server.url) for _ in range(n)]
    try:
        for i, c in enumerate(clients):
            c.set_demo(make_episode(rtc_meta, seed=20 + i))
        prev = [c.infer(make_obs(rtc_meta, i), seed=i)[10:] for i, c in enumerate(clients)]
        rtc = [{"prev_actions": prev[i], "delay": 3, "horizon": 10} if i % 2 else None for i in range(n)]
        alone = [c.infer(make_obs(rtc_meta, i), seed=50 + i, rtc=rtc[i]) for i, c in enumerate(clients)]
        together, sizes = infer_together(clients, [{"obs": make_obs(rtc_meta, i), "seed": 50 + i, "rtc": rtc[i]}
                                                   for i in range(n)])
        assert max(sizes) > 1, f"requests were never batched: {sizes}"
        for i in range(n):
            np.testing.assert_allclose(together[i], alone[i], atol=1e-5)
    finally:
        for c in clients:
            c.close()


def test_bad_rtc_field_is_refused_and_the_session_goes_on(server, rtc_meta):
    ep, obs = make_episode(rtc_meta, seed=5), make_obs(rtc_meta, 1)
    with ContextFlowClient(server.url) as client, connect(server.url) as raw:
        client.set_demo(ep)
        with pytest.raises(InvalidRequestError) as info:  # refused by the client before sending
            client.infer(obs, rtc={"prev_actions": np.zeros((10, 7)), "delay": 8, "horizon": 4})
        assert info.value.field == "rtc.delay"
        raw.recv()  # metadata
        raw.send(packb({"op": "set_demo", "demo": parse_episode(ep.to_wire(), rtc_meta).to_wire()}))
        raw.recv()
        raw.send(packb({**obs, "rtc": {"prev_actions": np.zeros((10, 7), np.float32), "delay": 8, "horizon": 4}}))
        reply = raw.recv()
        assert isinstance(reply, str) and '"rtc.delay"' in reply
        raw.send(packb(obs))  # the session is still served, plain
        assert unpackb(raw.recv())["actions"].shape == (H, 7)


# ---------------------------------------------------------------- the executor against the server

HZ = 50.0  # the test robot's control rate
LATENCY_S = 0.06  # injected per request: 3 control steps at 50 Hz, plus the server's own time


class Recorder:
    """The robot's policy: the real client, an injected delay per call, and a record of what was sent and got."""

    def __init__(self, client) -> None:
        self.client, self.metadata = client, client.metadata
        self.chunks: list[np.ndarray] = []
        self.sent: list[dict | None] = []

    def infer(self, obs, rtc=None):
        time.sleep(LATENCY_S)
        chunk = self.client.infer(obs, rtc=rtc)
        self.sent.append(rtc)
        self.chunks.append(chunk)
        return chunk


class AsyncRecorder(Recorder):
    async def infer(self, obs, rtc=None):
        await asyncio.sleep(LATENCY_S)
        chunk = await self.client.infer(obs, rtc=rtc)
        self.sent.append(rtc)
        self.chunks.append(chunk)
        return chunk


def check_execution(ex: ChunkExecutor, actions: list[np.ndarray], rec: Recorder, steps: int, rtc: bool) -> None:
    # every step once, in order, each from the row of its chunk that belongs to that step
    assert [t for t, _, _ in ex.trace] == list(range(steps))
    starts = {s.chunk: s.launched for s in ex.switches}
    for (t, chunk, row), action in zip(ex.trace, actions):
        assert row == t - starts[chunk]
        np.testing.assert_array_equal(action, rec.chunks[chunk - 1][row])
    rows = [(chunk, row) for _, chunk, row in ex.trace]
    assert len(set(rows)) == len(rows)  # nothing executed twice
    # the splice: at the measured delay; the delay sent is the max over the window of those measured before
    assert len(ex.switches) >= 4
    measured: list[int] = []
    for k, s in enumerate(ex.switches):
        assert s.index == s.step - s.launched
        if k:  # after the first chunk (which the robot waits for) the queue never ran dry: nothing waited
            assert s.delay == s.index >= round(LATENCY_S * HZ) - 1
            sent = rec.sent[k]
            if rtc:
                assert sent is not None
                assert sent["delay"] == s.sent_delay == min(max(measured), len(sent["prev_actions"]))
                assert len(sent["prev_actions"]) == H - (s.launched - ex.switches[k - 1].launched)
            else:
                assert sent is None
        measured.append(s.delay)
    assert [w[0] for w in ex.waits] == [0]


def run_paced(ex: ChunkExecutor, obs: dict, steps: int) -> list[np.ndarray]:
    actions, deadline = [], time.perf_counter()
    for _ in range(steps):
        ex.needs_observation()
        actions.append(ex.step(obs))
        deadline += 1 / HZ
        time.sleep(max(0.0, deadline - time.perf_counter()))
    return actions


@pytest.mark.parametrize("mode", ["rtc", "async"])
def test_executor_splices_at_the_measured_delay_without_gaps(server, rtc_meta, mode):
    steps = 90
    with ContextFlowClient(server.url) as client:
        client.set_demo(make_episode(rtc_meta, seed=6))
        rec = Recorder(client)
        with ChunkExecutor(rec, replan_every=5, mode=mode, control_hz=HZ) as ex:
            actions = run_paced(ex, make_obs(rtc_meta, 2), steps)
    check_execution(ex, actions, rec, steps, rtc=mode == "rtc")


def test_executor_with_the_async_client(server, rtc_meta):
    steps = 60

    async def main():
        async with AsyncContextFlowClient(server.url) as client:
            await client.set_demo(make_episode(rtc_meta, seed=7))
            rec = AsyncRecorder(client)
            ex = ChunkExecutor(rec, replan_every=5, mode="rtc", control_hz=HZ)
            obs, actions, deadline = make_obs(rtc_meta, 3), [], time.perf_counter()
            for _ in range(steps):
                actions.append(await ex.astep(obs))
                deadline += 1 / HZ
                await asyncio.sleep(max(0.0, deadline - time.perf_counter()))
            return ex, actions, rec

    ex, actions, rec = asyncio.run(main())
    check_execution(ex, actions, rec, steps, rtc=True)


@pytest.fixture(scope="module")
def l1_server(tmp_path_factory):
    path = tmp_path_factory.mktemp("l1") / "ckpt"
    save_checkpoint(build_policy(get_config("tiny", head="l1"), seed=0), path)
    srv = ServerProcess(["--ckpt", str(path)])
    yield srv
    srv.stop()


def test_rtc_mode_degrades_to_async_without_the_feature(l1_server, meta):
    with ContextFlowClient(l1_server.url) as client:
        assert "rtc" not in client.metadata["features"]
        client.set_demo(make_episode(meta, seed=8))
        rec = Recorder(client)
        with ChunkExecutor(rec, replan_every=5, mode="rtc", control_hz=HZ) as ex:
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                actions = run_paced(ex, make_obs(meta, 4), 60)
        assert not ex.rtc_active and any("real-time chunking" in str(w.message) for w in caught)
        check_execution(ex, actions, rec, 60, rtc=False)
        with connect(l1_server.url) as raw:  # and the server refuses rtc it cannot do, by name
            raw.recv()
            raw.send(packb({**make_obs(meta, 0), "rtc": GOOD}))
            reply = raw.recv()
            assert isinstance(reply, str) and '"field": "rtc"' in reply


def test_a_failed_background_request_is_raised_and_dropped(server, rtc_meta):
    with ContextFlowClient(server.url) as client:
        client.set_demo(make_episode(rtc_meta, seed=9))
        good = make_obs(rtc_meta, 5)
        bad = {**good, "state": np.full(rtc_meta.state_dim, np.nan, np.float32)}
        with ChunkExecutor(client, replan_every=5, mode="rtc") as ex:
            ex.step(good)
            while not ex.needs_observation():
                ex.step(good)
            ex.step(bad)  # this step's request fails in the background ...
            time.sleep(0.2)
            with pytest.raises(InvalidRequestError) as info:  # ... and the next step raises its error
                ex.step(good)
            assert info.value.field == "state"
            run_paced(ex, good, 30)  # then the loop goes on with new requests
            assert len(ex.switches) >= 2 and [t for t, _, _ in ex.trace] == list(range(ex.t))


def test_demo_obs_joint_attention_is_guided_too(rtc_meta):
    p = build_policy(get_config("tiny", attention="demo_obs_joint"), seed=0)
    demo = parse_episode(make_episode(rtc_meta, seed=3).to_wire(), rtc_meta)
    cache = p.encode_demo(demo.to_wire())
    obs = [parse_observation(make_obs(rtc_meta, 0), rtc_meta).to_model(demo.prompt)]
    prev = sample(p, obs, cache, [1])[0]
    plain = sample(p, obs, cache, [2])
    assert np.array_equal(sample(p, obs, cache, [2], rtc=[{"prev_actions": prev, "delay": 0, "horizon": H}]), plain)
    guided = sample(p, obs, cache, [2], rtc=[{"prev_actions": prev, "delay": 10, "horizon": 10}])[0]
    assert np.abs(guided[:10] - prev[:10]).mean() < np.abs(plain[0][:10] - prev[:10]).mean() / 4


# ---------------------------------------------------------------- the bundle, with its action prior


@pytest.fixture(scope="module")
def bench():
    """bench/rtc_bench.py, whose `continuity` is the measurement (docs/RTC.md cites its command)."""
    return importlib.import_module("bench.rtc_bench")


@pytest.fixture(scope="module")
def libero_episodes():
    """Two recorded episodes of one LIBERO-Object task (data/incontext): the demo, and the robot's run."""
    pytest.importorskip("av")
    from contextflow.datasets import read_episodes

    episodes = read_episodes(ROOT / "data" / "incontext" / "libero_object")
    return episodes[0], episodes[1]


@pytest.mark.parametrize("scale", [0.0, 0.5, 1.0])
def test_rtc_holds_with_the_action_prior_on_the_bundle(bench, libero_episodes, scale):
    """checkpoints/default served at correction scale 0, 0.5 and 1, the real client on 127.0.0.1: a new chunk's
    first 4 rows (delay 4, replan 5) follow the previous chunk's rest at most half as far off as the same seed
    unguided, and the step at the splice is smaller than unguided's."""
    demo, run = libero_episodes
    srv = ServerProcess(["--ckpt", str(ROOT / "checkpoints" / "default"), "--correction-scale", str(scale)])
    try:
        assert srv.url.startswith("ws://127.0.0.1:")
        m = bench.continuity(srv.url, demo, run, starts=list(range(0, 100, 20)), replan=5, delay=4, seed=0)
    finally:
        srv.stop()
    assert m["unguided"] > 0.02  # the chunks do disagree unguided (measured 0.06-0.07)
    assert m["guided"] <= 0.5 * m["unguided"], m
    assert m["guided_jump"] < m["unguided_jump"], m
