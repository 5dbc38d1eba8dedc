"""Fair share (issue 37): a session that sends faster than its budget is read no faster, then closed; a robot
beside it keeps its answers; a 50 Hz robot is never throttled; probes and handshakes have budgets of their own.
Behaviour, not timing: counts, close codes, metrics (the machine is shared)."""

from __future__ import annotations

import threading
import time
import urllib.error
import urllib.request

import numpy as np
import pytest
from conftest import ServerProcess, make_obs, wait_until
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from contextflow.client import ContextFlowClient, OverloadedError
from contextflow.protocol import packb, parse_error_text

RATE, BURST, CLOSE_AFTER = 20.0, 5.0, 1.0
RESET = packb({"op": "reset"})


@pytest.fixture(scope="module")
def server(tiny_ckpt, episode_file):
    """Small budgets, so a loop goes over them quickly: 20 requests/s per session in bursts of 5, closed after 1 s
    over; 5 probes/s server-wide, waiting at most 0.5 s for a turn."""
    srv = ServerProcess(["--ckpt", str(tiny_ckpt), "--default-demo", str(episode_file), "--grpc-port", "0",
                         "--session-rate", str(RATE), "--session-burst", str(BURST),
                         "--rate-close-after", str(CLOSE_AFTER), "--probe-rate", "5", "--budget-max-wait", "0.5"])
    import re

    assert wait_until(lambda: "grpc listening on" in srv.log(), timeout=30), srv.log()
    srv.grpc_target = re.search(r"grpc listening on ([\d.]+:\d+)", srv.log()).group(1)
    yield srv
    srv.stop()


def metric(server: ServerProcess, name: str) -> float:
    """server.metric, waiting out the probe budget's refusals (this module floods it on purpose)."""
    for _ in range(50):
        status, text = server.get("/metrics")
        if status == 200:
            return sum(float(line.rsplit(" ", 1)[1]) for line in text.splitlines() if line.startswith(name))
        assert status == 429, (status, text)
        time.sleep(0.2)
    raise AssertionError("/metrics refused 50 times in a row")


def loop_until_closed(url: str, frame: bytes, limit: int = 2000) -> tuple[int, float, object, str | None]:
    """Send `frame` in a closed loop until the server closes -> (replies, seconds, the close, the last text frame)."""
    replies, last_text = 0, None
    started = time.monotonic()
    with connect(url, compression=None, max_size=None) as ws:
        ws.recv()  # metadata
        try:
            for _ in range(limit):
                ws.send(frame)
                reply = ws.recv(timeout=30)
                if isinstance(reply, str):
                    last_text = reply
                else:
                    replies += 1
        except ConnectionClosed as exc:
            return replies, time.monotonic() - started, exc.rcvd, last_text
    raise AssertionError(f"not closed after {limit} requests")


def test_a_looping_session_is_read_at_its_budget_then_closed_with_1008(server):
    throttled, closed = (metric(server, f'contextflow_{m}{{transport="websocket"}}')
                         for m in ("throttled_sessions_total", "rate_closed_sessions_total"))
    replies, seconds, close, text = loop_until_closed(server.url, RESET)
    # never served faster than the bucket: its burst plus RATE a second (a slow machine serves fewer)
    assert replies <= BURST + RATE * seconds + 1
    assert seconds >= CLOSE_AFTER  # over its budget for that long before the close
    assert close.code == 1008 and close.reason.startswith("rate_limited"), close
    err = parse_error_text(text)
    assert err.code == "rate_limited" and "--session-rate" in err.message
    assert metric(server, 'contextflow_throttled_sessions_total{transport="websocket"}') == throttled + 1
    assert metric(server, 'contextflow_rate_closed_sessions_total{transport="websocket"}') == closed + 1
    assert metric(server, 'contextflow_throttled_requests_total{transport="websocket"}') > 0
    assert metric(server, 'contextflow_errors_total{code="rate_limited"}') >= 1


def test_a_robot_beside_looping_sessions_keeps_getting_its_answers(server, meta):
    obs = make_obs(meta, 3)
    robot = ContextFlowClient(server.url)
    first = robot.infer(obs, seed=5)
    stop = threading.Event()
    loops_closed = []

    def loop() -> None:
        while not stop.is_set():  # a client that ignores the close and comes straight back
            loops_closed.append(loop_until_closed(server.url, RESET)[2].code)

    loopers = [threading.Thread(target=loop) for _ in range(3)]
    for t in loopers:
        t.start()
    try:
        assert wait_until(lambda: len(loops_closed) >= 3, timeout=60)
        answers = []
        for _ in range(20):  # within its own budget (20/s), with no error and the same answer as alone
            answers.append(robot.infer(obs, seed=5))
            time.sleep(0.1)
    finally:
        stop.set()
        for t in loopers:
            t.join(timeout=60)
        robot.close()
    for actions in answers:
        np.testing.assert_array_equal(actions, first)
    assert set(loops_closed) == {1008}


def test_a_robot_sending_at_50_hz_is_never_throttled(tiny_ckpt, episode_file, meta):
    # The default budget (100 requests/s, bursts of 50): 50 Hz is half of it, even in pairs sent back to back.
    srv = ServerProcess(["--ckpt", str(tiny_ckpt), "--default-demo", str(episode_file)])
    try:
        with ContextFlowClient(srv.url) as robot:
            obs = make_obs(meta, 4)
            due = time.monotonic()
            for tick in range(75):  # 3 s at 50 Hz, two requests each 40 ms, back to back: an infer and a reset
                robot.infer(obs)
                robot.reset()
                due = max(due + 0.04, time.monotonic() - 0.04)  # a late tick is skipped, as a control loop does
                time.sleep(max(0.0, due - time.monotonic()))
        assert srv.metric("contextflow_throttled_requests_total") == 0
        assert srv.metric("contextflow_throttled_sessions_total") == 0
    finally:
        srv.stop()


def test_probes_wait_their_turn_and_are_refused_past_the_longest_wait(server):
    statuses: list[int] = []
    refusals: list[tuple[int, str]] = []  # (status, body) of every refused probe, checked here (a failed assert in
    failures: list[BaseException] = []  # a thread is only a warning); anything else a probe raised

    def probe() -> None:
        for _ in range(6):
            try:
                with urllib.request.urlopen(server.http + "/healthz", timeout=10) as r:
                    statuses.append(r.status)
            except urllib.error.HTTPError as e:
                statuses.append(e.code)
                refusals.append((e.code, e.read().decode()))
            except BaseException as e:  # noqa: BLE001 - reported by the test below
                failures.append(e)

    probers = [threading.Thread(target=probe) for _ in range(6)]
    for t in probers:
        t.start()
    with ContextFlowClient(server.url) as robot:  # sessions open beside the probes: their own budget
        robot.reset()
    for t in probers:
        t.join(timeout=60)
    assert not any(t.is_alive() for t in probers) and not failures, failures
    # 36 probes from 6 at a time at 5/s, each waiting at most 0.5 s for its turn: some served, some refused
    assert len(statuses) == 36 and set(statuses) == {200, 429}, statuses
    assert refusals and all(code == 429 and body.startswith("rate_limited") for code, body in refusals), refusals
    assert metric(server, 'contextflow_throttled_requests_total{transport="http"}') > 0


def test_a_client_closed_for_its_rate_says_overloaded(server, meta):
    with ContextFlowClient(server.url) as robot:
        with pytest.raises(OverloadedError, match="--session-rate"):
            for _ in range(2000):
                robot.reset()
        robot.infer(make_obs(meta, 0))  # the next request opens a new session


def test_the_budgets_are_in_the_metadata(server):
    with ContextFlowClient(server.url) as robot:
        limits = robot.metadata["limits"]
    assert limits["session_rate"] == RATE and limits["session_burst"] == BURST
    assert limits["rate_close_after_s"] == CLOSE_AFTER and limits["probe_rate"] == 5
    assert limits["handshake_rate"] == 50


# ------------------------------------------------------------------ gRPC: the same budgets


def needs_grpc():
    """grpcio, skipped per test (a module-level importorskip here once skipped the websocket tests above too)."""
    return pytest.importorskip("grpc")


def test_a_looping_grpc_stream_is_closed_resource_exhausted(server):
    import queue

    grpc = needs_grpc()

    from contextflow.protocol import contextflow_pb2 as pb
    from contextflow.protocol import contextflow_pb2_grpc as pb_grpc
    from contextflow.protocol.grpc_wire import ERROR_CODE_KEY

    closed = metric(server, 'contextflow_rate_closed_sessions_total{transport="grpc"}')
    channel = grpc.insecure_channel(server.grpc_target)
    requests: queue.Queue = queue.Queue()
    replies = pb_grpc.ContextFlowStub(channel).Session(iter(requests.get, None))
    next(replies)  # metadata
    errors, started = [], time.monotonic()
    try:
        with pytest.raises(grpc.RpcError) as info:
            for _ in range(2000):
                requests.put(pb.Request(reset=pb.Reset()))
                reply = next(replies)
                if reply.WhichOneof("kind") == "error":
                    errors.append(reply.error.code)
        assert info.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        assert dict(info.value.trailing_metadata())[ERROR_CODE_KEY] == "rate_limited"
        assert errors == ["rate_limited"]  # the error reply, then the stream's end
        assert time.monotonic() - started >= CLOSE_AFTER
    finally:
        requests.put(None)
        channel.close()
    assert metric(server, 'contextflow_rate_closed_sessions_total{transport="grpc"}') == closed + 1


def test_grpc_health_shares_the_probe_budget(server):
    grpc = needs_grpc()
    from contextflow.protocol import contextflow_pb2 as pb
    from contextflow.protocol import contextflow_pb2_grpc as pb_grpc

    codes: list = []

    def probe() -> None:
        with grpc.insecure_channel(server.grpc_target) as channel:
            stub = pb_grpc.ContextFlowStub(channel)
            for _ in range(6):
                try:
                    codes.append(stub.Health(pb.HealthRequest(), timeout=10).serving)
                except grpc.RpcError as exc:
                    codes.append(exc.code())

    probers = [threading.Thread(target=probe) for _ in range(6)]
    for t in probers:
        t.start()
    for t in probers:
        t.join()
    assert True in codes and grpc.StatusCode.RESOURCE_EXHAUSTED in codes
