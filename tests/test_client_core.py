"""The sync and async clients take their decisions in one place (client/core.py): against the real server, which
evicts the demo (a --cache-bytes with room for one), drops the link under a request (SIGKILLed while it computes a
slow chunk, --flow-steps 100, and restarted on the same port) and stays silent past the client's timeout, both send
the same frames, reconnect, restore the demo, answer with the in-process model's actions and raise the same errors,
step for step. The clients are the real ones, their I/O primitives logged (every connect, frame sent, close and
backoff sleep), not replaced."""

from __future__ import annotations

import asyncio
import signal
import socket
import threading
import time
from typing import Any

import numpy as np
import pytest
from conftest import ServerProcess, expected_actions, make_episode, make_obs
from websockets.sync.client import connect

from contextflow.client import AsyncContextFlowClient, Backoff, ContextFlowClient, NoDemoError, ReceiveTimeoutError
from contextflow.protocol import OP_KEY, make_set_demo, packb, parse_episode, unpackb

SILENT_S = 0.001  # the client's timeout for the silent step: no model call answers within 1 ms
FLOW_STEPS = 100  # ~0.3 s a chunk for the tiny model: long enough to kill the server under a request
# the restart takes seconds: enough attempts to outlast it (failed connects and their sleeps are collapsed in the log)
OPTIONS = {"timeout": 30.0, "backoff": Backoff(attempts=40, first_s=0.05, max_s=1.0)}


def _sent(frame: bytes) -> str:
    return "send " + unpackb(frame).get(OP_KEY, "infer")


class LoggedSync(ContextFlowClient):
    def __init__(self, url: str, log: list[str], **kwargs: Any) -> None:
        self.log = log
        super().__init__(url, **kwargs)

    def _io_connect(self) -> Any:
        try:
            conn = super()._io_connect()
        except BaseException:
            self.log.append("connect failed")
            raise
        self.log.append("connect")
        return conn

    def _io_send(self, conn: Any, frame: bytes) -> None:
        self.log.append(_sent(frame))
        super()._io_send(conn, frame)

    def _io_close(self, conn: Any) -> None:
        self.log.append("close")
        super()._io_close(conn)

    def _io_sleep(self, seconds: float) -> None:
        self.log.append("sleep")
        super()._io_sleep(seconds)


class LoggedAsync(AsyncContextFlowClient):
    def __init__(self, url: str, log: list[str], **kwargs: Any) -> None:
        self.log = log
        super().__init__(url, **kwargs)

    async def _io_connect(self) -> Any:
        try:
            conn = await super()._io_connect()
        except BaseException:
            self.log.append("connect failed")
            raise
        self.log.append("connect")
        return conn

    async def _io_send(self, conn: Any, frame: bytes) -> None:
        self.log.append(_sent(frame))
        await super()._io_send(conn, frame)

    async def _io_close(self, conn: Any) -> None:
        self.log.append("close")
        await super()._io_close(conn)

    async def _io_sleep(self, seconds: float) -> None:
        self.log.append("sleep")
        await super()._io_sleep(seconds)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Servers:
    """The real server on one port, with a demo cache that holds one demo; `restart()` SIGKILLs it and starts a
    fresh one on the same port (a fresh server knows no session and no demo)."""

    def __init__(self, ckpt, demo_nbytes: int) -> None:
        self.args = ["--ckpt", str(ckpt), "--cache-bytes", str(int(demo_nbytes * 1.5)),
                     "--flow-steps", str(FLOW_STEPS), "--inline-max-ms", "0"]
        self.port = free_port()
        self.srv = ServerProcess(self.args, port=self.port)

    def restart_under(self, log: list[str]) -> threading.Thread:
        """Once the client logged its next request sent, SIGKILL the server while it computes that request's chunk,
        then start a fresh one on the same port (in a thread: the client is blocked in that request meanwhile)."""
        start = len(log)

        def kill_and_restart() -> None:
            deadline = time.monotonic() + 60
            while "send infer" not in log[start:] and time.monotonic() < deadline:
                time.sleep(0.002)
            time.sleep(0.03)  # the frame is read; the chunk takes ~0.3 s
            self.srv.proc.send_signal(signal.SIGKILL)
            self.srv.proc.wait(30)
            self.srv = ServerProcess(self.args, port=self.port)

        thread = threading.Thread(target=kill_and_restart)
        thread.start()
        return thread

    def evict(self, meta, seed: int) -> None:
        """Another robot sets another demo: the one slot goes to it (least recently used out)."""
        with connect(self.srv.url, compression=None, max_size=None) as ws:
            ws.recv()  # metadata
            ws.send(packb(make_set_demo(parse_episode(make_episode(meta, seed=seed).to_wire(), meta))))
            assert unpackb(ws.recv(timeout=60))["ok"]

    def stop(self) -> None:
        self.srv.stop()


@pytest.fixture(scope="module")
def demo_nbytes(tiny_policy, meta) -> int:
    from contextflow.server.demo_pool import DemoPool

    return DemoPool(0).entry_bytes(tiny_policy.encode_demo(parse_episode(make_episode(meta, seed=0).to_wire(),
                                                                         meta).to_wire()))


def session(servers: Servers, meta, client, call) -> tuple[list[str], list[np.ndarray]]:
    """One session through every path of core.py against the real server; `call(name, *args)` runs a client
    method (awaited or not). -> (what each step came to, then the client's log), the answers."""
    episode, obs = make_episode(meta, seed=5), make_obs(meta, 0)
    outcomes, answers = [], []

    def step(label: str, name: str, *args: Any) -> None:
        client.log.append(f"-- {label}")
        try:
            result = call(name, *args)
            outcomes.append(f"{label}: {name} -> {type(result).__name__}")
            if isinstance(result, np.ndarray):
                answers.append(result)
        except (NoDemoError, ReceiveTimeoutError) as err:
            outcomes.append(f"{label}: {name} raised {type(err).__name__}")

    step("demo", "set_demo", episode)
    servers.evict(meta, seed=6)
    step("evicted", "infer", obs, 1)
    client.timeout = SILENT_S
    step("silent", "infer", obs, 1)
    client.timeout = OPTIONS["timeout"]
    step("after silence", "infer", obs, 1)
    restarting = servers.restart_under(client.log)
    step("dropped", "infer", obs, 1)
    restarting.join(120)
    assert not restarting.is_alive()
    step("reset", "reset")
    step("no demo", "infer", obs, 1)
    step("close", "close")
    return outcomes + collapsed(client.log), answers


def collapsed(log: list[str]) -> list[str]:
    """The log without the connects refused while the server restarted, and each run of backoff sleeps as one (how
    many it takes depends on how long the restart takes)."""
    out: list[str] = []
    for entry in log:
        if entry == "connect failed" or (entry == "sleep" and out and out[-1] == "sleep"):
            continue
        out.append(entry)
    return out


def test_both_clients_take_the_same_steps_against_the_real_server(tiny_ckpt, meta, demo_nbytes):
    from contextflow.model import load_checkpoint

    servers = Servers(tiny_ckpt, demo_nbytes)
    try:
        sync = LoggedSync(servers.srv.url, [], **OPTIONS)
        steps, answers = session(servers, meta, sync, lambda name, *args: getattr(sync, name)(*args))
        evictions = servers.srv.metric("contextflow_demo_cache_evictions_total")  # this server's: since the restart

        async def run_async() -> tuple[list[str], list[np.ndarray]]:
            loop = asyncio.get_running_loop()
            client = await LoggedAsync.connect(servers.srv.url, log=[], **OPTIONS)

            def call(name: str, *args: Any) -> Any:  # from the script's thread: its calls block
                return asyncio.run_coroutine_threadsafe(getattr(client, name)(*args), loop).result()

            return await loop.run_in_executor(None, session, servers, meta, client, call)

        async_steps, async_answers = asyncio.run(run_async())
    finally:
        servers.stop()
    assert steps[:8] == ["demo: set_demo -> dict", "evicted: infer -> ndarray",
                         "silent: infer raised ReceiveTimeoutError", "after silence: infer -> ndarray",
                         "dropped: infer -> ndarray", "reset: reset -> NoneType", "no demo: infer raised NoDemoError",
                         "close: close -> NoneType"]
    assert steps[8:] == [
        "connect",
        "-- demo", "send set_demo",
        "-- evicted", "send infer", "send set_demo", "send infer",  # demo_evicted: the demo again, then the request
        "-- silent", "send infer", "close",  # no reply in time: the connection is dropped and the error raised
        "-- after silence", "connect", "send set_demo", "send infer",  # reconnects and restores the demo first
        "-- dropped", "send infer", "close", "sleep", "connect", "send set_demo", "send infer",  # killed: reconnect
        "-- reset", "send reset", "-- no demo", "send infer", "-- close", "close",
    ]
    assert async_steps == steps
    assert evictions == 0  # the restarted server never evicted: its one demo is the restored one
    # every answer is the in-process model's for the demo at that seed: the restored demo is the one that was set
    policy = load_checkpoint(tiny_ckpt)
    policy.set_sampling(policy.sampling.replace(flow_steps=FLOW_STEPS))  # as the server samples
    want = expected_actions(policy, meta, make_episode(meta, seed=5), make_obs(meta, 0), 1)
    evictor = expected_actions(policy, meta, make_episode(meta, seed=6), make_obs(meta, 0), 1)
    assert np.abs(want - evictor).max() > 1e-2  # the evicting demo answers apart: a wrong restore would show
    assert len(answers) == len(async_answers) == 3
    for got in answers + async_answers:
        np.testing.assert_allclose(got, want, atol=1e-5)
