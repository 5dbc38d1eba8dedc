"""The sync and async clients take their decisions in one place (client/core.py): over a scripted transport both
send the same frames, reconnect, restore the demo and raise the same errors, step for step."""

from __future__ import annotations

import asyncio
from typing import Any

import numpy as np
import pytest
from websockets.exceptions import ConnectionClosedError

from contextflow.client import AsyncContextFlowClient, Backoff, ContextFlowClient, NoDemoError, ReceiveTimeoutError
from contextflow.protocol import OP_KEY, DemoSpec, Episode, Metadata, ValidationError, error_text, packb, unpackb

META = Metadata(preset="tiny", cameras=("image",), image_size=(8, 8), state_dim=2, action_dim=2, action_horizon=4,
                flow_steps=2, demo_spec=DemoSpec(2, 4, 4))
EPISODE = Episode(images={"image": np.zeros((6, 8, 8, 3), np.uint8)}, state=np.zeros((6, 2), np.float32),
                  actions=np.zeros((6, 2), np.float32), prompt="go")
OBS = {"images": {"image": np.zeros((8, 8, 3), np.uint8)}, "state": np.zeros(2, np.float32)}


class FakeServer:
    """Answers frames as contextflow-serve would; `faults` are what the next infer meets instead ("evicted",
    "drop": the link breaks under it, "silent": no reply). Every connect, frame and close goes into `log`."""

    def __init__(self) -> None:
        self.log: list[str] = []
        self.faults: list[str] = []
        self.demo = False

    def reply(self, frame: bytes) -> Any:
        msg = unpackb(frame)
        op = msg.get(OP_KEY, "infer")
        self.log.append(f"send {op}")
        if op == "set_demo":
            self.demo = True
            return packb({"ok": True, "demo_id": "d" * 64, "cached": False, "encode_ms": 0.0})
        if op == "reset":
            self.demo = False
            return packb({"ok": True})
        fault = self.faults.pop(0) if self.faults else None
        if fault == "evicted":
            self.demo = False
            return error_text(ValidationError("evicted", "demo", code="demo_evicted"))
        if fault in ("drop", "silent"):
            return fault
        if not self.demo:
            return error_text(ValidationError("no demo", "demo", code="no_demo"))
        return packb({"actions": np.ones((4, 2), np.float32), "server_timing": {"infer_ms": 1.0}})


class FakeConnection:
    def __init__(self, server: FakeServer) -> None:
        self.server, self.open, self.pending = server, True, [packb(META.to_dict())]
        server.log.append("connect")

    def send(self, frame: bytes) -> None:
        self.pending.append(self.server.reply(frame))

    def recv(self, timeout: float | None = None) -> Any:
        reply = self.pending.pop(0)
        if reply == "drop":
            self.open = False
            raise ConnectionClosedError(None, None)
        if reply == "silent":
            raise TimeoutError
        return reply

    def close(self) -> None:
        self.open = False
        self.server.log.append("close")


class AsyncFakeConnection(FakeConnection):
    async def send(self, frame: bytes) -> None:
        FakeConnection.send(self, frame)

    async def recv(self) -> Any:
        if self.pending[0] == "silent":
            await asyncio.sleep(1)  # past the client's timeout: asyncio's TimeoutError
        return FakeConnection.recv(self)

    async def close(self) -> None:
        FakeConnection.close(self)


class SyncClient(ContextFlowClient):
    def _io_connect(self) -> FakeConnection:
        return FakeConnection(self.server)

    def _io_sleep(self, seconds: float) -> None:
        self.server.log.append("sleep")


class AsyncClient(AsyncContextFlowClient):
    async def _io_connect(self) -> AsyncFakeConnection:
        return AsyncFakeConnection(self.server)

    async def _io_sleep(self, seconds: float) -> None:
        self.server.log.append("sleep")


def session(server: FakeServer, call: Any) -> list[str]:
    """One session through every path of core.py; `call(name, *args)` runs a client method (awaited or not)."""
    outcomes = []
    for name, args, faults in (("set_demo", (EPISODE,), []), ("infer", (OBS,), ["evicted"]),
                               ("infer", (OBS,), ["drop"]), ("infer", (OBS,), ["silent"]), ("infer", (OBS,), []),
                               ("reset", (), []), ("infer", (OBS,), []), ("close", (), [])):
        server.faults = faults
        try:
            outcomes.append(f"{name} -> {type(call(name, *args)).__name__}")
        except (NoDemoError, ReceiveTimeoutError) as err:
            outcomes.append(f"{name} raised {type(err).__name__}")
    return outcomes + server.log


def test_both_clients_take_the_same_steps():
    options = {"timeout": 0.05, "backoff": Backoff(attempts=2, first_s=0.0)}
    server = SyncClient.server = FakeServer()
    client = SyncClient("ws://fake", **options)
    steps = session(server, lambda name, *args: getattr(client, name)(*args))

    async def run_async() -> list[str]:
        loop = asyncio.get_running_loop()
        server = AsyncClient.server = FakeServer()
        client = await AsyncClient.connect("ws://fake", **options)
        def call(name: str, *args: Any) -> Any:  # from the script's thread: its calls block
            return asyncio.run_coroutine_threadsafe(getattr(client, name)(*args), loop).result()

        return await loop.run_in_executor(None, session, server, call)

    assert steps == asyncio.run(run_async())
    assert steps[:8] == ["set_demo -> dict", "infer -> ndarray", "infer -> ndarray", "infer raised ReceiveTimeoutError",
                         "infer -> ndarray", "reset -> NoneType", "infer raised NoDemoError", "close -> NoneType"]
    assert steps[8:] == [
        "connect", "send set_demo",
        "send infer", "send set_demo", "send infer",  # evicted: the demo again, then the request once more
        "send infer", "close", "sleep", "connect", "send set_demo", "send infer",  # dropped: reconnect, restore
        "send infer", "close",  # no reply in time: the connection is dropped and the error raised
        "connect", "send set_demo", "send infer",  # the next request reconnects and restores the demo first
        "send reset", "send infer", "close",
    ]
