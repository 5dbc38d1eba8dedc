"""Hostile load (issue 24): a decode bomb, a ping flood, a peer that does not read, idle sessions, one address
taking every slot, poisoned demos beside benign robots. Each test states the bound it holds, as counts or ratios."""

from __future__ import annotations

import base64
import itertools
import json
import os
import resource
import socket
import subprocess
import sys
import threading
import time

import msgpack
import numpy as np
import pytest
from conftest import ServerProcess, make_episode, make_obs, wait_until
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import connect

from contextflow.client import ContextFlowClient
from contextflow.protocol import make_set_demo, packb, parse_episode, unpackb


def proc_status(pid: int, key: str) -> int:
    """A /proc/PID/status figure in bytes (VmRSS, VmHWM)."""
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith(key + ":"):
                return int(line.split()[1]) * 1024
    raise KeyError(key)


def raw_session(url: str):
    ws = connect(url, compression=None, max_size=None, legacy=True)
    ws.recv()  # metadata
    return ws


class RawPeer:
    """A websocket client on a bare socket that sends what it is told and reads nothing after the handshake (its
    receive buffer is made small, so the server's writes pile up on the server's side)."""

    def __init__(self, port: int) -> None:
        self.sock = socket.socket()
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        self.sock.connect(("127.0.0.1", port))
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall((f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n"
                           f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n"
                           ).encode())
        head = b""
        while b"\r\n\r\n" not in head:
            head += self.sock.recv(1)
        assert head.startswith(b"HTTP/1.1 101"), head

    @staticmethod
    def frame(opcode: int, payload: bytes) -> bytes:
        """One masked client frame (mask 0: the payload goes as is)."""
        n = len(payload)
        length = bytes([0x80 | n]) if n < 126 else (bytes([0x80 | 126]) + n.to_bytes(2, "big") if n < 65536
                                                    else bytes([0x80 | 127]) + n.to_bytes(8, "big"))
        return bytes([0x80 | opcode]) + length + b"\0\0\0\0" + payload

    def send_until_cut(self, data: bytes, times: int, timeout_s: float) -> int:
        """Send `data` up to `times` times; -> how many went out before the server cut the connection."""
        self.sock.settimeout(timeout_s)
        for i in range(times):
            try:
                self.sock.sendall(data)
            except (BrokenPipeError, ConnectionResetError):
                return i
            except socket.timeout:  # the server stopped reading: what went out is what it took
                return i
        return times

    def close(self) -> None:
        self.sock.close()


# ------------------------------------------------------------------ one server for the connection-level attacks


@pytest.fixture(scope="module")
def server(tiny_ckpt, episode_file):
    srv = ServerProcess(["--ckpt", str(tiny_ckpt), "--default-demo", str(episode_file), "--ping-interval", "1",
                         "--ping-timeout", "1", "--max-write-buffer", str(1 << 20)])
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def witness(server, meta):
    """Another robot, served throughout: its answer never changes."""
    client = ContextFlowClient(server.url)
    obs = make_obs(meta, 0)
    before = client.infer(obs, seed=0)
    yield lambda: np.testing.assert_array_equal(client.infer(obs, seed=0), before)
    client.close()


def bomb(containers: int) -> bytes:
    """msgpack arrays of 1000 empty arrays each: one byte per container."""
    return msgpack.packb([[[]] * 1000] * (containers // 1000))


def test_decode_bomb_is_refused_within_its_element_budget(server, witness):
    # 4 M one-byte containers (a 4 MB frame). Decoding it whole costs ~70x its bytes in Python objects and seconds
    # of a frozen event loop; within the budget (--max-frame-elements, 131072) the server stops after that many.
    frame = bomb(4_000_000)
    started = time.perf_counter()
    msgpack.unpackb(frame)  # what decoding it whole costs, here
    whole_s = time.perf_counter() - started
    hwm_before = proc_status(server.proc.pid, "VmHWM")
    refused_s, errors = [], []
    for _ in range(3):
        ws = raw_session(server.url)
        started = time.perf_counter()
        ws.send(frame)
        errors.append(json.loads(ws.recv(timeout=60))["error"])
        refused_s.append(time.perf_counter() - started)
        ws.close()
        witness()
    grown = proc_status(server.proc.pid, "VmHWM") - hwm_before
    # bounded in memory: the frame's bytes (a few copies) and the budget's objects, not 70x the frame
    assert grown < 12 * len(frame), (grown, len(frame))
    # bounded in work: the refusal, network included, costs a fraction of decoding the frame whole
    assert min(refused_s) < 0.5 * whole_s, (refused_s, whole_s)
    for err in errors:
        assert err["code"] == "bad_frame" and "max_frame_elements" in err["message"], err


def test_decode_bomb_closes_the_connection(server, witness):
    ws = raw_session(server.url)
    ws.send(bomb(200_000))
    assert json.loads(ws.recv(timeout=60))["error"]["code"] == "bad_frame"
    with pytest.raises(ConnectionClosed) as info:
        ws.recv(timeout=10)
    assert info.value.rcvd.code == 1008 and "max_frame_elements" in info.value.rcvd.reason
    witness()


def test_ping_flood_is_cut_at_the_write_buffer_limit(server, witness):
    # A peer that pings and never reads: every ping queues a pong. 400 k pings of 125 bytes (50 MB of pongs); the
    # server must cut the peer once its pending writes pass --max-write-buffer (1 MiB here; the kernel's socket
    # buffers hold a few MB more), not buffer them all.
    before = server.metric('contextflow_errors_total{code="write_buffer_full"}')
    hwm_before = proc_status(server.proc.pid, "VmHWM")
    peer = RawPeer(server.port)
    pings = RawPeer.frame(0x9, b"p" * 125) * 1000
    try:
        sent = peer.send_until_cut(pings, 400, timeout_s=30) * 1000
    finally:
        peer.close()
    assert sent < 200_000, sent  # cut after well under half of the flood (~40-60 k pings: 1 MiB + socket buffers)
    assert wait_until(lambda: server.metric('contextflow_errors_total{code="write_buffer_full"}') == before + 1)
    assert proc_status(server.proc.pid, "VmHWM") - hwm_before < 32 * 2**20
    witness()


def test_a_peer_that_stops_reading_is_cut(server, meta, witness):
    # It sends requests whose replies (60 KB error frames) it never reads: the server's sends block on a full
    # socket, and websockets' keepalive ping waits behind them forever. The watchdog cuts the peer once its
    # write buffer has not drained for --ping-timeout (1 s here).
    before = server.metric('contextflow_errors_total{code="not_reading"}')
    sessions_before = server.metric("contextflow_sessions")
    peer = RawPeer(server.port)
    request = RawPeer.frame(0x2, packb({"op": "x" * 60_000}))
    try:
        sent = peer.send_until_cut(request, 500, timeout_s=5)
        assert sent < 500  # the server stopped reading: its replies pile up
        assert wait_until(lambda: server.metric("contextflow_sessions") == sessions_before, timeout=20)
    finally:
        peer.close()
    assert server.metric('contextflow_errors_total{code="not_reading"}') == before + 1
    witness()


# ------------------------------------------------------------------ sessions that hold the server without using it


@pytest.fixture(scope="module")
def guarded_server(tiny_ckpt, episode_file):
    srv = ServerProcess(["--ckpt", str(tiny_ckpt), "--default-demo", str(episode_file), "--idle-timeout", "1",
                         "--max-sessions-per-address", "3"])
    yield srv
    srv.stop()


def test_idle_sessions_are_closed_and_active_ones_kept(guarded_server, meta):
    idle = [raw_session(guarded_server.url) for _ in range(2)]  # websockets answers pings: only idle, not dead
    with ContextFlowClient(guarded_server.url) as active:
        deadline = time.monotonic() + 4  # four idle timeouts
        while time.monotonic() < deadline:
            assert active.infer(make_obs(meta, 0)).shape == (50, 7)
            time.sleep(0.3)
        for ws in idle:
            with pytest.raises(ConnectionClosed) as info:
                ws.recv(timeout=5)
            assert info.value.rcvd.code == 1000 and "idle-timeout" in info.value.rcvd.reason
        assert guarded_server.metric('contextflow_errors_total{code="idle_timeout"}') == 2
        assert guarded_server.metric("contextflow_sessions") == 1
        assert active.infer(make_obs(meta, 0)).shape == (50, 7)


def test_sessions_per_address_are_capped(guarded_server):
    held = [raw_session(guarded_server.url) for _ in range(3)]
    try:
        with pytest.raises(InvalidStatus) as info:
            connect(guarded_server.url)
        assert info.value.response.status_code == 503
        assert b"--max-sessions-per-address" in info.value.response.body
    finally:
        for ws in held:
            ws.close()
    assert wait_until(lambda: guarded_server.metric("contextflow_sessions") == 0)
    raw_session(guarded_server.url).close()  # a slot again


def test_open_files_soft_limit_is_raised_to_the_hard_one(tiny_ckpt):
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    low = min(256, hard)
    if low == hard:
        pytest.skip("the hard limit leaves nothing to raise")
    resource.setrlimit(resource.RLIMIT_NOFILE, (low, hard))  # inherited by the server process
    try:
        srv = ServerProcess(["--ckpt", str(tiny_ckpt), "--no-warmup"])
    finally:
        resource.setrlimit(resource.RLIMIT_NOFILE, (soft, hard))
    try:
        with open(f"/proc/{srv.proc.pid}/limits") as f:
            line = next(line for line in f if line.startswith("Max open files"))
        assert line.split()[3:5] == [str(hard), str(hard)], line
    finally:
        srv.stop()


# ------------------------------------------------------------------ --default-demo errors


def _demo_files(tmp_path, meta) -> dict:
    ok = make_episode(meta, seed=5)
    files = {}
    np.save(tmp_path / "array.npy", np.zeros(3))
    (tmp_path / "array.npz").write_bytes((tmp_path / "array.npy").read_bytes())  # an .npy named .npz
    files["npy_named_npz"] = tmp_path / "array.npz"
    ok.save(tmp_path / "ok.npz")
    data = (tmp_path / "ok.npz").read_bytes()
    (tmp_path / "truncated.npz").write_bytes(data[: len(data) // 2])
    files["truncated"] = tmp_path / "truncated.npz"
    np.savez(tmp_path / "scalar_images.npz", state=ok.state, actions=ok.actions,
             **{f"images/{c}": np.zeros((), np.uint8) for c in meta.cameras})
    files["scalar_images"] = tmp_path / "scalar_images.npz"
    np.savez(tmp_path / "huge.npz", state=np.full_like(ok.state, 3e38), actions=ok.actions,
             **{f"images/{c}": v for c, v in ok.images.items()})
    files["huge_state"] = tmp_path / "huge.npz"
    return files


@pytest.mark.parametrize("case", ["npy_named_npz", "truncated", "scalar_images", "huge_state"])
def test_bad_default_demo_exits_2_with_a_message(case, tiny_ckpt, tmp_path, meta):
    path = _demo_files(tmp_path, meta)[case]
    done = subprocess.run([sys.executable, "-m", "contextflow.server.cli", "--ckpt", str(tiny_ckpt), "--port", "0",
                           "--no-warmup", "--torch-threads", "1", "--default-demo", str(path)],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2, done.stderr[-2000:]
    assert "Traceback" not in done.stderr, done.stderr[-2000:]
    assert "contextflow-serve:" in done.stderr and ("default_demo" in done.stderr or str(path) in done.stderr)


# ------------------------------------------------------------------ poisoned demos beside benign robots


def _benign_loop(url: str, meta, seed: int, stop: threading.Event, counts: list, i: int) -> None:
    with ContextFlowClient(url) as c:
        c.set_demo(make_episode(meta, seed=seed))
        obs = make_obs(meta, seed)
        while not stop.is_set():
            c.infer(obs)
            counts[i] += 1


def _poisoned_loop(url: str, meta, seed: int, active: threading.Event, stop: threading.Event) -> None:
    """A robot whose demo holds finite but absurd states (3e38): set_demo once, then an infer every 50 ms (a robot
    replanning at 20 Hz)."""
    episode = make_episode(meta, seed=seed)
    demo = {**episode.to_wire(), "state": np.full_like(episode.state, 3e38)}
    ws = raw_session(url)
    try:
        ws.send(packb({"op": "set_demo", "demo": demo}))
        ws.recv(timeout=60)
        frame = packb(make_obs(meta, seed))
        while not stop.is_set():
            if active.wait(0.05):
                ws.send(frame)
                ws.recv(timeout=60)
                time.sleep(0.05)
    finally:
        ws.close()


def _poisoned_robots(url: str, meta, active, stop) -> None:
    """Four poisoned robots in a process of their own, so that their client work does not take the benign clients'
    interpreter lock: what the benign robots measure is the server."""
    robots = [threading.Thread(target=_poisoned_loop, args=(url, meta, 10 + i, active, stop)) for i in range(4)]
    for t in robots:
        t.start()
    for t in robots:
        t.join(timeout=120)


def test_poisoned_demos_do_not_slow_benign_robots(tiny_ckpt, meta):
    # Four benign robots infer as fast as they can; four poisoned ones join in every other phase. Benign answers per
    # phase with poisoned neighbours must stay within 30% of those without. The server before the fix (a retry storm)
    # measured 0.29; today's measures 0.76-1.07 on the 2-core box, where the poisoners' own client process takes a
    # share of the two cores whatever the server does, so the bound sits between the two with room for that noise.
    import multiprocessing

    srv = ServerProcess(["--ckpt", str(tiny_ckpt)])
    ctx = multiprocessing.get_context("fork")
    stop, active = ctx.Event(), ctx.Event()
    counts = [0] * 4
    threads = [threading.Thread(target=_benign_loop, args=(srv.url, meta, i, stop, counts, i)) for i in range(4)]
    poisoners = ctx.Process(target=_poisoned_robots, args=(srv.url, meta, active, stop), daemon=True)
    try:
        poisoners.start()
        for t in threads:
            t.start()
        assert wait_until(lambda: sum(counts) > 20, timeout=60)
        phases: dict[bool, list[int]] = {False: [], True: []}
        for phase in range(10):  # alternating, so the box's slow phases hit both alike
            poisoned = phase % 2 == 1
            (active.set if poisoned else active.clear)()
            time.sleep(0.3)  # let the phase settle
            start = sum(counts)
            time.sleep(2.0)
            phases[poisoned].append(sum(counts) - start)
        ratio = sum(phases[True]) / sum(phases[False])
        assert ratio > 0.7, f"benign answers per phase, alone {phases[False]}, beside poisoned {phases[True]}"
        assert srv.log().count("Traceback") <= 3  # rate-limited, if any
    finally:
        stop.set()
        active.set()
        for t in threads:
            t.join(timeout=60)
        poisoners.join(timeout=60)
        srv.stop()


# ------------------------------------------------------------------ the demo cache's budget is real memory


def distinct_demo_frames(meta, n: int):
    """n set_demo frames of one subsampled demo under n prompts: n distinct demos, cheap to build."""
    episode = parse_episode(make_episode(meta, seed=7).to_wire(), meta)
    for i in range(n):
        episode.prompt = f"distinct demo {i}"
        episode._hash = None
        yield packb(make_set_demo(episode))


def test_many_distinct_demos_keep_rss_within_the_budget(tiny_ckpt, meta):
    # 16 MiB of budget, ~3000 distinct demos (about 3x what fits). Before: ~150 KiB of RSS per demo against 8.5 KiB
    # counted, so RSS grew ~30x the budget; now RSS grows at most 1.5x the budget, and /metrics shows both figures.
    budget = 16 * 2**20
    # no request budget: this one session sends 3000 demos as fast as the server takes them (memory, not rate)
    srv = ServerProcess(["--ckpt", str(tiny_ckpt), "--cache-bytes", str(budget), "--session-rate", "0"])
    ws = raw_session(srv.url)
    try:
        frames = distinct_demo_frames(meta, 3000)
        for frame in itertools.islice(frames, 20):  # the set_demo path's own first allocations
            ws.send(frame)
            assert unpackb(ws.recv(timeout=60))["ok"]
        rss_before = proc_status(srv.proc.pid, "VmRSS")
        for frame in frames:
            ws.send(frame)
            assert unpackb(ws.recv(timeout=60))["ok"]
        grown = proc_status(srv.proc.pid, "VmRSS") - rss_before
        assert srv.metric("contextflow_demo_cache_evictions_total") > 1000  # the budget was passed many times over
        assert grown < 1.5 * budget, (grown / budget, srv.metric("contextflow_demo_cache_bytes"))
        assert srv.metric("contextflow_demo_cache_bytes") <= budget
        assert srv.metric("contextflow_process_resident_bytes") > 0
        assert 0 < srv.metric("contextflow_demo_cache_pool_bytes") <= 1.5 * budget
    finally:
        ws.close()
        srv.stop()
