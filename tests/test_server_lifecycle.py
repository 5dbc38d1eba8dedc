"""Start-up choices, /healthz and /metrics, reconnects across a server restart, SIGTERM."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from conftest import ServerProcess, expected_actions, make_episode, make_obs, wait_until
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from contextflow.client import Backoff, ConnectionLostError, ContextFlowClient
from contextflow.protocol import packb, unpackb


def test_healthz_and_metrics(tiny_ckpt, meta):
    srv = ServerProcess(["--ckpt", str(tiny_ckpt)])
    try:
        assert srv.get("/healthz") == (200, "ok\n")
        with ContextFlowClient(srv.url) as c:
            c.set_demo(make_episode(meta, seed=1))
            c.infer(make_obs(meta, 0))
            with connect(srv.url, legacy=True) as raw:  # our client refuses this itself; send it raw
                raw.recv()
                raw.send(packb({"state": [1.0]}))
                assert isinstance(raw.recv(), str)
                assert srv.metric("contextflow_sessions") == 2
        status, text = srv.get("/metrics")
        assert status == 200
        for line in ('contextflow_requests_total{op="infer"} 2', 'contextflow_requests_total{op="set_demo"} 1',
                     'contextflow_errors_total{code="missing_field"} 1', "# TYPE contextflow_batch_size histogram",
                     'contextflow_batch_size_bucket{le="+Inf"} 1', "contextflow_batch_size_count 1",
                     "# TYPE contextflow_request_latency_seconds histogram", "contextflow_demo_cache_entries 1",
                     "# TYPE contextflow_sessions gauge"):
            assert line in text, line
        assert srv.metric("contextflow_demo_cache_bytes") > 0
        assert srv.metric('contextflow_request_latency_seconds_count{op="infer"}') == 2
        assert srv.get("/nowhere")[0] in (400, 426)  # not a websocket upgrade: refused by the handshake
    finally:
        assert srv.stop() == 0


def test_reconnect_restores_the_demo(tiny_ckpt, meta, tiny_policy):
    ep, obs = make_episode(meta, seed=2), make_obs(meta, 3)
    first = ServerProcess(["--ckpt", str(tiny_ckpt)])
    port = first.port
    client = ContextFlowClient(first.url, backoff=Backoff(attempts=6, first_s=0.05, max_s=0.5))
    try:
        client.set_demo(ep)
        before = client.infer(obs, seed=1)
        assert first.stop() == 0  # the session is gone with the server
        second = ServerProcess(["--ckpt", str(tiny_ckpt)], port=port)
        try:
            after = client.infer(obs, seed=1)  # reconnects, re-sends the demo, then infers
            assert second.metric('contextflow_requests_total{op="set_demo"}') == 1
            assert second.metric('contextflow_errors_total{code="no_demo"}') == 0
        finally:
            second.stop()
    finally:
        client.close()
    np.testing.assert_allclose(after, before, atol=1e-5)
    np.testing.assert_allclose(after, expected_actions(tiny_policy, meta, ep, obs, 1), atol=1e-5)


def test_gone_server_raises_connection_lost(tiny_ckpt, meta):
    srv = ServerProcess(["--ckpt", str(tiny_ckpt)])
    client = ContextFlowClient(srv.url, backoff=Backoff(attempts=2, first_s=0.01, max_s=0.02))
    srv.stop()
    started = time.monotonic()
    with pytest.raises(ConnectionLostError):
        client.infer(make_obs(meta, 0))
    assert time.monotonic() - started < 5
    client.close()


def test_sigterm_finishes_in_flight_then_closes_1001_and_exits_0(episode_file, meta):
    # The `cpu` preset takes ~0.4 s for a batch of 16 here: SIGTERM lands while it runs.
    srv = ServerProcess(["--preset", "cpu", "--default-demo", str(episode_file), "--max-batch", "16"])
    busy = [connect(srv.url, compression=None, max_size=None, legacy=True) for _ in range(16)]
    idle = connect(srv.url, compression=None, max_size=None, legacy=True)
    for ws in (*busy, idle):
        ws.recv()
    for ws in busy:
        ws.send(packb(make_obs(meta, 0)))
    time.sleep(0.1)
    srv.proc.send_signal(15)
    time.sleep(0.05)
    idle.send(packb(make_obs(meta, 1)))  # arrives while draining: not answered, the session closes 1001
    for ws in busy:
        reply = ws.recv(timeout=30)
        assert not isinstance(reply, str), reply
        assert unpackb(reply)["actions"].shape == (50, 7)  # every in-flight request was answered
    for ws in (*busy, idle):
        with pytest.raises(ConnectionClosed) as info:
            ws.recv(timeout=20)
        assert info.value.rcvd.code == 1001
    assert srv.proc.wait(30) == 0
    assert "server stopped" in srv.log()


def test_sigterm_with_a_sync_client_attached(tiny_ckpt, meta):
    srv = ServerProcess(["--ckpt", str(tiny_ckpt)])
    with ContextFlowClient(srv.url) as c:
        c.set_demo(make_episode(meta, seed=3))
        ended: list[BaseException] = []  # how the hammering ended: asserted below, not swallowed in the thread
        answered = [0]

        def hammer() -> None:  # until the server's going away ends it (bounded, so a hang shows as a failure)
            try:
                deadline = time.monotonic() + 120
                while time.monotonic() < deadline:
                    c.infer(make_obs(meta, 0))
                    answered[0] += 1
            except BaseException as e:  # noqa: BLE001 - the test looks at it
                ended.append(e)

        t = threading.Thread(target=hammer)
        t.start()
        assert wait_until(lambda: answered[0] > 0 or ended, timeout=30)
        assert srv.stop() == 0
        t.join(60)
        assert not t.is_alive(), "the client's infer hung after the server stopped"
    # the server went away while requests were in flight: each in-flight one was answered, then the client saw the
    # connection close (and could not reconnect to a stopped server), not a timeout nor an `internal` error
    assert answered[0] > 0
    assert len(ended) == 1 and type(ended[0]) is ConnectionLostError, ended
    assert "Traceback" not in srv.log(), srv.log()[-3000:]


def _serve(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "contextflow.server.cli", "--port", "0", *args],
                          capture_output=True, text=True, timeout=timeout)


def test_no_flags_serve_the_bundled_checkpoint():
    from contextflow.server.loading import bundled_checkpoint

    bundled = bundled_checkpoint()
    assert bundled is not None, "checkpoints/default (the README's default model) is missing"
    srv = ServerProcess([])
    try:
        assert "RANDOM WEIGHTS" not in srv.log() and str(bundled) in srv.log()
        with ContextFlowClient(srv.url) as c:
            assert c.metadata["preset"] == "cpu" and c.metadata["cameras"] == ["image", "wrist_image"]
    finally:
        assert srv.stop() == 0


def test_no_checkpoint_and_no_preset_tells_what_to_pass(monkeypatch, tmp_path):
    from contextflow.server import loading

    monkeypatch.setattr(loading, "BUNDLED_CHECKPOINTS", (tmp_path / "none",))  # as on an install without one
    with pytest.raises(loading.NoModelError, match=r"--ckpt.*--preset"):
        loading.load_policy(None, None, "cpu")


def test_bad_checkpoint_path_is_a_clear_error(tmp_path):
    result = _serve("--ckpt", str(tmp_path / "missing"))
    assert result.returncode == 2 and "missing" in result.stderr


def test_preset_without_checkpoint_warns_loudly():
    srv = ServerProcess(["--preset", "tiny"])
    try:
        assert "RANDOM WEIGHTS" in srv.log()
        with ContextFlowClient(srv.url) as c:
            assert c.metadata["preset"] == "tiny"
            assert c.metadata["weights"] == "random" and c.metadata["semantics"] == {}
        status, text = srv.get("/healthz")  # probes still pass; whoever reads it is told
        assert status == 200 and "RANDOM WEIGHTS" in text
    finally:
        assert srv.stop() == 0


def test_metadata_says_trained_weights_and_what_the_actions_mean(tiny_ckpt, tmp_path):
    import json
    import shutil

    ckpt = tmp_path / "ckpt"
    shutil.copytree(tiny_ckpt, ckpt)
    (ckpt / "train_config.json").write_text(json.dumps({
        "features": {"name": "libero", "cameras": {"image": "image"}, "state": ["state"], "actions": ["actions"]},
        "dataset": {"fps": 10.0, "robot_type": "panda", "state_names": [f"s{i}" for i in range(8)],
                    "action_names": ["dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"]}}))
    srv = ServerProcess(["--ckpt", str(ckpt)])
    try:
        with ContextFlowClient(srv.url) as c:
            m = c.metadata
        assert m["weights"] == "trained" and m["precision"] == "fp32"  # auto on a CPU: fp32
        sem = m["semantics"]
        assert sem["actions"] == {"keys": ["actions"], "names": ["dx", "dy", "dz", "droll", "dpitch", "dyaw",
                                                                 "gripper"]}
        assert sem["state"]["keys"] == ["state"] and sem["fps"] == 10.0 and sem["robot_type"] == "panda"
        assert "norm_stats.json" in sem["normalization"]
        assert srv.get("/healthz") == (200, "ok\n")
    finally:
        assert srv.stop() == 0


@pytest.mark.parametrize("loop", ["asyncio", "uvloop", "auto"])
def test_either_event_loop_serves_the_same_answers(loop, tiny_ckpt, meta, tiny_policy):
    ep, obs = make_episode(meta, seed=4), make_obs(meta, 4)
    srv = ServerProcess(["--ckpt", str(tiny_ckpt), "--event-loop", loop])
    try:
        with ContextFlowClient(srv.url) as c:
            c.set_demo(ep)
            got = c.infer(obs, seed=2)
    finally:
        assert srv.stop() == 0
    ran = "asyncio" if loop == "asyncio" else "uvloop"  # auto: uvloop, which the [server] extra installs
    assert any(f"event loop: {ran}" in line for line in srv.output), "".join(srv.output)
    np.testing.assert_allclose(got, expected_actions(tiny_policy, meta, ep, obs, 2), atol=1e-5)


def test_uvloop_asked_for_but_missing_is_a_clear_error(tiny_ckpt, tmp_path):
    (tmp_path / "uvloop.py").write_text("raise ImportError('No module named uvloop')\n")  # shadows the real one
    out = subprocess.run([sys.executable, "-m", "contextflow.server.cli", "--ckpt", str(tiny_ckpt), "--event-loop",
                          "uvloop"], capture_output=True, text=True, timeout=120,
                         env={**os.environ, "PYTHONPATH": str(tmp_path)})
    assert out.returncode == 2
    assert "--event-loop uvloop" in out.stderr and "--event-loop asyncio" in out.stderr, out.stderr


def test_bf16_serving_answers_close_to_fp32(tiny_ckpt, meta):
    demo, obs = make_episode(meta, seed=3), make_obs(meta, 3)
    answers = {}
    for dtype in ("fp32", "bf16"):
        srv = ServerProcess(["--ckpt", str(tiny_ckpt), "--dtype", dtype])
        try:
            with ContextFlowClient(srv.url) as c:
                assert c.metadata["precision"] == dtype
                c.set_demo(demo)
                answers[dtype] = c.infer(obs, seed=5)
        finally:
            assert srv.stop() == 0
    a, b = answers["fp32"], answers["bf16"]
    assert a.dtype == b.dtype == np.float32 and not np.array_equal(a, b)  # bf16 really ran
    assert np.abs(a - b).max() < 0.1 * max(1.0, np.abs(a).max())


def test_listening_beyond_loopback_without_a_token_warns(tiny_ckpt):
    srv = ServerProcess(["--ckpt", str(tiny_ckpt), "--host", "0.0.0.0"])
    try:
        assert "without --auth-token" in srv.log()
        assert srv.get("/healthz")[0] == 200  # reachable through the loopback interface too
    finally:
        assert srv.stop() == 0
    quiet = ServerProcess(["--ckpt", str(tiny_ckpt), "--host", "0.0.0.0", "--auth-token", "secret"])
    try:
        assert "without --auth-token" not in quiet.log()
    finally:
        assert quiet.stop() == 0
    local = ServerProcess(["--ckpt", str(tiny_ckpt)])
    try:
        assert "without --auth-token" not in local.log()
    finally:
        assert local.stop() == 0


def test_event_loop_stays_responsive_during_a_long_model_call(episode_file, meta):
    # The `cpu` preset takes ~0.5 s for a batch of 16 here: long enough to see a blocked loop.
    srv = ServerProcess(["--preset", "cpu", "--default-demo", str(episode_file), "--max-batch", "16"])
    sessions = [connect(srv.url, compression=None, max_size=None, legacy=True) for _ in range(16)]
    try:
        for ws in sessions:
            ws.recv()
        obs = make_obs(meta, 0)  # 32x32 images: resized to the preset's 64x64 by the server
        for ws in sessions:
            ws.send(packb(obs))
        time.sleep(0.05)
        started = time.perf_counter()
        assert srv.get("/healthz")[0] == 200
        with connect(srv.url, legacy=True) as fresh:
            assert unpackb(fresh.recv())["preset"] == "cpu"
        responsive_s = time.perf_counter() - started
        replies = [unpackb(ws.recv(timeout=60)) for ws in sessions]
        busy_s = time.perf_counter() - started
        assert all(r["actions"].shape == (50, 7) for r in replies)
        assert max(r["server_timing"]["infer_ms"] for r in replies) > 200
        # relative, not absolute: on a loaded box both stretch (0.43 s against 2.0 s beside two evaluations); a
        # blocked loop would answer only once the batch is done, responsive_s ~ busy_s
        assert responsive_s < busy_s / 3, (responsive_s, busy_s)
    finally:
        for ws in sessions:
            ws.close()
        srv.stop()
