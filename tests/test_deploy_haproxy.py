"""Replicas behind a real HAProxy running the shipped deploy/haproxy.cfg (only its addresses changed): a replica
killed mid-loop, a replica drained by SIGTERM, sessions spread over the replicas. Real `contextflow-serve`
processes, real clients; docs/DEPLOY.md."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from conftest import ServerProcess, make_episode, make_obs, unavailable, wait_until

from contextflow.client import ContextFlowClient

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "deploy"))
from local_haproxy import CONFIG, Balancer, find_haproxy, free_port  # noqa: E402



@pytest.fixture(autouse=True, scope="module")
def _haproxy():
    """The real HAProxy: outside CI these tests skip without it, in CI (.ci/run installs it) they fail."""
    if find_haproxy() is None:
        unavailable("haproxy is not installed (apt-get install -y haproxy; .ci/run does it): these tests need the "
                    "real one")

TOKEN = "deploy-test-token"  # replicas run with auth, as deployed: probes pass without it, robots send it
REPLICAS = 3
ROBOTS = 9
SETTLE_CALLS = 5  # successful calls each robot must make after an event before the test looks at the outcome


class Fleet:
    """REPLICAS `contextflow-serve` processes (started side by side, both ports) behind one HAProxy."""

    def __init__(self, ckpt: Path) -> None:
        self.args = ["--ckpt", str(ckpt), "--auth-token", TOKEN]
        self.grpc_ports = [free_port() for _ in range(REPLICAS)]  # fixed: a restarted replica keeps its address
        self.replicas: list[ServerProcess] = [None] * REPLICAS  # type: ignore[list-item]
        self.clients: list[ContextFlowClient] = []  # the current test's, closed after it
        self._start_all()
        self.lb = Balancer([r.port for r in self.replicas], grpc_replica_ports=self.grpc_ports)

    def _args(self, i: int) -> list[str]:
        return [*self.args, "--grpc-port", str(self.grpc_ports[i])]

    def _start_all(self) -> None:
        def start(i: int) -> None:
            self.replicas[i] = ServerProcess(self._args(i))

        threads = [threading.Thread(target=start, args=(i,)) for i in range(REPLICAS)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        if not all(self.replicas):
            self.stop()
            raise RuntimeError("a replica did not start")

    def restart(self, i: int) -> None:
        self.replicas[i] = ServerProcess(self._args(i), port=self.replicas[i].port)

    def sessions(self) -> list[int]:
        """Open sessions per replica (each replica's own /metrics, not the balancer's view); 0 for a dead one."""
        return [int(r.metric("contextflow_sessions")) if r.proc.poll() is None else 0 for r in self.replicas]

    def client(self, grpc: bool = False) -> ContextFlowClient:
        self.clients.append(ContextFlowClient(self.lb.grpc_url if grpc else self.lb.url, api_key=TOKEN))
        return self.clients[-1]

    def close_clients(self) -> None:
        for c in self.clients:
            c.close()
        self.clients.clear()

    def stop(self) -> None:
        if getattr(self, "lb", None) is not None:
            self.lb.stop()
        for r in self.replicas:
            if r is not None and r.proc.poll() is None:
                r.stop()


@pytest.fixture(scope="module")
def whole_fleet(tiny_ckpt):
    f = Fleet(tiny_ckpt)
    yield f
    f.stop()


@pytest.fixture
def fleet(whole_fleet):
    """The module's fleet as a test should find it: every replica up (a test may have killed one), no sessions."""
    for i, r in enumerate(whole_fleet.replicas):
        if r.proc.poll() is not None:
            whole_fleet.restart(i)
    lb = whole_fleet.lb
    assert lb.wait_status({name: "UP" for name in lb.names}, timeout=30), lb.status()
    assert wait_until(lambda: whole_fleet.sessions() == [0] * REPLICAS, timeout=30), whole_fleet.sessions()
    yield whole_fleet
    whole_fleet.close_clients()


@dataclass
class Call:
    started: float
    outcome: object  # True: the robot's own answer; else "wrong answer" or the exception


@dataclass
class Robot:
    """A robot loop through the balancer: its own demo, the same observation and seed every call, so every answer
    must equal its first one, whichever replica computes it (a replica without the demo could not)."""

    client: ContextFlowClient
    obs: dict
    seed: int
    expected: np.ndarray = field(init=False)
    calls: list[Call] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.expected = self.client.infer(self.obs, seed=self.seed)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        while not self._stop.is_set():
            started = time.monotonic()
            try:
                actions = self.client.infer(self.obs, seed=self.seed)
                outcome: object = True if np.allclose(actions, self.expected, atol=1e-4) else "wrong answer"
            except Exception as exc:  # recorded, not raised: the test says which calls failed and when
                outcome = exc
            self.calls.append(Call(started, outcome))

    def ok_since(self, t: float) -> int:
        return sum(1 for c in self.calls if c.started >= t and c.outcome is True)

    def failures(self, since: float = 0.0) -> list[Call]:
        return [c for c in self.calls if c.started >= since and c.outcome is not True]

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(60)


def start_robots(fleet: Fleet, meta, n: int, grpc: bool = False) -> list[Robot]:
    robots = []
    for i in range(n):
        client = fleet.client(grpc)
        client.set_demo(make_episode(meta, seed=i))
        robots.append(Robot(client, make_obs(meta, i), seed=i))
    return robots


def settle(robots: list[Robot], since: float) -> None:
    """Wait until every robot made SETTLE_CALLS good calls that started after `since` (a liveness bound only)."""
    assert wait_until(lambda: all(r.ok_since(since) >= SETTLE_CALLS for r in robots), timeout=90), \
        [(r.ok_since(since), r.failures()[-1:]) for r in robots]


def stop_robots(robots: list[Robot]) -> None:
    for r in robots:
        r.stop()


def set_demos(fleet: Fleet, replicas: list[int]) -> int:
    return sum(int(fleet.replicas[i].metric('contextflow_requests_total{op="set_demo"}')) for i in replicas)


def test_shipped_config_is_valid_and_pins_the_tested_settings():
    text = CONFIG.read_text()
    for line in ("balance leastconn", "option httpchk GET /healthz", "timeout tunnel 1h",
                 "bind :50051 proto h2", "server replica1 10.0.0.11:50051 proto h2 port 8000 check-proto h1"):  # h2 end to end
        assert line in text, line
    result = subprocess.run([find_haproxy(), "-c", "-f", str(CONFIG)], capture_output=True, text=True)
    assert result.returncode == 0, result.stdout + result.stderr


@pytest.mark.parametrize("transport", ["websocket", "grpc"])
def test_sigkill_mid_loop_every_robot_carries_on_with_its_demo_resent(fleet, meta, transport):
    demos_before = set_demos(fleet, [1, 2])
    robots = start_robots(fleet, meta, ROBOTS, grpc=transport == "grpc")
    try:
        settle(robots, 0.0)
        before = fleet.sessions()
        assert sum(before) == ROBOTS and before[0] >= 1, before
        fleet.replicas[0].proc.kill()
        assert fleet.lb.wait_status({"r1": "DOWN", "g1": "DOWN"}, timeout=30), fleet.lb.status()
        outage_over = time.monotonic()  # the balancer knows: from here on no call may fail
        settle(robots, outage_over)
    finally:
        stop_robots(robots)
    late = [(i, c.outcome) for i, r in enumerate(robots) for c in r.failures(since=outage_over)]
    assert not late, late
    wrong = [(i, c) for i, r in enumerate(robots) for c in r.calls if c.outcome == "wrong answer"]
    assert not wrong, wrong  # never an answer computed without the robot's own demo
    after = fleet.sessions()
    assert after[0] == 0 and sum(after) == ROBOTS, after
    # The survivors' robots set their demo once; each of the killed replica's robots re-sent its demo once.
    assert set_demos(fleet, [1, 2]) - demos_before == ROBOTS

    # A replica that comes back on its address is probed up again, and leastconn gives it the new sessions.
    fleet.restart(0)
    assert fleet.lb.wait_status({"r1": "UP", "g1": "UP"}, timeout=30), fleet.lb.status()
    for _ in range(3):
        fleet.client(grpc=transport == "grpc")
    assert fleet.sessions()[0] == 3, fleet.sessions()


def test_grpc_standard_health_answers_through_the_balancer(fleet):
    """HTTP/2 end to end: grpc.health.v1 (a unary call) and the ContextFlow Session stream pass HAProxy."""
    grpc = pytest.importorskip("grpc")
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    with grpc.insecure_channel(fleet.lb.grpc_url.removeprefix("grpc://")) as channel:
        reply = health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(), timeout=10)
    assert reply.status == health_pb2.HealthCheckResponse.SERVING
    with fleet.client(grpc=True) as client:
        assert client.metadata["protocol"] == "contextflow/1"


@pytest.mark.parametrize("transport", ["websocket", "grpc"])
def test_sigterm_drains_a_replica_and_new_sessions_land_on_the_others(fleet, meta, transport):
    grpc = transport == "grpc"
    robots = start_robots(fleet, meta, ROBOTS, grpc=grpc)
    newcomers: list[ContextFlowClient] = []
    try:
        settle(robots, 0.0)
        before = fleet.sessions()
        assert before[0] >= 1, before
        drained = fleet.replicas[0]
        drained.proc.send_signal(signal.SIGTERM)
        assert drained.proc.wait(60) == 0, drained.log()
        assert "server stopped" in drained.log()
        exited = time.monotonic()
        for i in range(4):
            newcomers.append(fleet.client(grpc))
            newcomers[-1].set_demo(make_episode(meta, seed=100 + i))
        assert fleet.lb.wait_status({"r1": "DOWN", "g1": "DOWN"}, timeout=30), fleet.lb.status()
        settle(robots, exited)
    finally:
        stop_robots(robots)
    failed = [(i, c.outcome) for i, r in enumerate(robots) for c in r.failures()]
    assert not failed, failed  # a drain loses nothing: in-flight calls answered, unanswered ones re-sent
    after = fleet.sessions()
    assert after[0] == 0 and sum(after) == ROBOTS + len(newcomers), after
    for c in newcomers:
        assert c.infer(make_obs(meta, 0)).shape == (meta.action_horizon, meta.action_dim)


def test_sixteen_sessions_spread_within_two_of_even(fleet, meta):
    clients: list[ContextFlowClient | None] = [None] * 16
    barrier = threading.Barrier(len(clients))

    def connect(i: int) -> None:  # all at once, as robots after a site's power cut
        barrier.wait()
        clients[i] = fleet.client()

    threads = [threading.Thread(target=connect, args=(i,)) for i in range(len(clients))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert all(clients)
    counts = fleet.sessions()
    even = len(clients) / REPLICAS
    assert sum(counts) == len(clients) and all(abs(n - even) <= 2 for n in counts), counts
