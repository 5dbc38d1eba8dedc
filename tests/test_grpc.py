"""gRPC beside websockets against a real server with both ports open: the same answers, the documented error codes,
sessions of both transports batched together, the same token, the same drain; the clients over grpc://."""

from __future__ import annotations

import asyncio
import os
import queue
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import (
    ServerProcess, expected_actions, infer_together, make_episode, make_obs, unavailable, wait_until,
)

grpc = pytest.importorskip("grpc")

from contextflow.client import (  # noqa: E402
    AsyncContextFlowClient, ContextFlowClient, NoDemoError, UnauthorizedError,
)
from contextflow.protocol import contextflow_pb2 as pb  # noqa: E402
from contextflow.protocol import contextflow_pb2_grpc as pb_grpc  # noqa: E402
from contextflow.protocol.grpc_wire import ERROR_CODE_KEY, reply_message, request_proto, to_tensor  # noqa: E402

TOL = 1e-5


class BothPorts(ServerProcess):
    """A server started with --grpc-port 0; `.grpc_url` once it printed 'grpc listening on HOST:PORT'."""

    def __init__(self, args: list[str]) -> None:
        super().__init__([*args, "--grpc-port", "0"])
        assert wait_until(lambda: "grpc listening on" in self.log(), timeout=30), self.log()
        self.grpc_target = re.search(r"grpc listening on ([\d.]+:\d+)", self.log()).group(1)
        self.grpc_url = f"grpc://{self.grpc_target}"


@pytest.fixture(scope="module")
def server(tiny_ckpt):
    srv = BothPorts(["--ckpt", str(tiny_ckpt), "--batch-window-ms", "50"])
    yield srv
    srv.stop()


class RawSession:
    """A Session stream through the generated stub alone: requests in, replies out, one at a time."""

    def __init__(self, target: str, token: str | None = None) -> None:
        self.channel = grpc.insecure_channel(target)
        self.stub = pb_grpc.ContextFlowStub(self.channel)
        self.requests: queue.Queue = queue.Queue()
        auth = (("authorization", f"Bearer {token}"),) if token else None
        self.replies = self.stub.Session(iter(self.requests.get, None), metadata=auth)

    def ask(self, request: pb.Request) -> pb.Reply:
        self.requests.put(request)
        return next(self.replies)

    def close(self) -> None:
        self.requests.put(None)
        self.channel.close()


def test_same_seeded_observation_gives_the_same_actions_over_both_transports(server, meta, tiny_policy):
    episode, obs = make_episode(meta, seed=1, steps=60), make_obs(meta, 0)
    answers = {}
    for url in (server.url, server.grpc_url):
        with ContextFlowClient(url) as client:
            demo = client.set_demo(episode)
            answers[url] = client.infer(obs, seed=7)
            assert client.server_timing["batch_size"] == 1 and client.server_timing["total_ms"] > 0
    np.testing.assert_array_equal(answers[server.url], answers[server.grpc_url])  # alone: bit for bit
    np.testing.assert_allclose(answers[server.grpc_url], expected_actions(tiny_policy, meta, episode, obs, 7), atol=TOL)

    async def over_async() -> np.ndarray:
        async with AsyncContextFlowClient(server.grpc_url) as client:
            reply = await client.set_demo(episode)
            assert reply["cached"] and reply["demo_id"] == demo["demo_id"]  # one demo store for both transports
            return await client.infer(obs, seed=7)

    np.testing.assert_array_equal(asyncio.run(over_async()), answers[server.url])


def test_metadata_health_and_session_over_the_generated_stub(server, meta):
    with ContextFlowClient(server.url) as ws:
        ws_metadata = ws.metadata
    raw = RawSession(server.grpc_target)
    try:
        assert raw.stub.Health(pb.HealthRequest()).serving
        unary = raw.stub.Metadata(pb.MetadataRequest())
        assert (unary.protocol, list(unary.cameras), unary.action_horizon) == ("contextflow/1", list(meta.cameras), 50)
        first = next(raw.replies)  # every stream starts with the metadata, as a websocket connection does
        assert first.WhichOneof("kind") == "metadata" and reply_message(first) == ws_metadata
        from contextflow.client import wire

        demo = raw.ask(request_proto(wire.unpackb(wire.demo_frame(make_episode(meta, seed=2), meta))))
        assert demo.set_demo.ok and len(demo.set_demo.demo_id) == 64
        infer = raw.ask(request_proto(wire.unpackb(wire.infer_frame(make_obs(meta, 1), meta, seed=3))))
        actions = reply_message(infer)["actions"]
        assert actions.shape == (50, 7) and actions.dtype == np.float32
        by_id = pb.Request(infer=pb.Infer(obs=request_proto(wire.unpackb(wire.infer_frame(
            make_obs(meta, 1), meta, seed=3))).infer.obs))
        by_id.infer.obs.demo_id = demo.set_demo.demo_id
        np.testing.assert_array_equal(reply_message(raw.ask(by_id))["actions"], actions)
        assert raw.ask(pb.Request(reset=pb.Reset())).reset.ok
        assert raw.ask(request_proto(wire.unpackb(wire.infer_frame(make_obs(meta, 1), meta)))).error.code == "no_demo"
    finally:
        raw.close()


def _obs_proto(meta, **change) -> pb.Request:
    from contextflow.client import wire

    request = request_proto(wire.unpackb(wire.infer_frame(make_obs(meta, 0), meta)))
    for key, value in change.items():
        if key == "images":
            request.infer.obs.images.clear()
            for cam, t in value.items():
                request.infer.obs.images[cam].CopyFrom(t)
        elif value is None:
            request.infer.obs.ClearField(key)
        else:
            getattr(request.infer.obs, key).CopyFrom(value)
    return request


def test_bad_inputs_over_grpc_get_the_documented_codes(server, meta):
    img = make_obs(meta, 0)["images"][meta.cameras[0]]
    cases = [
        (pb.Request(), "unknown_op", "op"),
        (pb.Request(set_demo=pb.SetDemo()), "missing_field", "demo"),
        (_obs_proto(meta), "no_demo", "demo"),
        (_obs_proto(meta, state=None), "missing_field", "state"),
        (_obs_proto(meta, state=to_tensor(np.zeros(3, np.float32))), "invalid_field", "state"),
        (_obs_proto(meta, state=to_tensor(np.full(8, np.nan, np.float32))), "invalid_field", "state"),
        (_obs_proto(meta, images={"elbow": to_tensor(img), **{c: to_tensor(img) for c in meta.cameras}}),
         "unknown_camera", "images.elbow"),
        (_obs_proto(meta, images={meta.cameras[0]: to_tensor(img)}), "missing_field", f"images.{meta.cameras[1]}"),
    ]
    seed = _obs_proto(meta)
    seed.infer.obs.seed = 2**63
    cases.append((seed, "invalid_field", "seed"))
    unknown = _obs_proto(meta)
    unknown.infer.obs.demo_id = "0" * 64
    cases.append((unknown, "no_demo", "demo_id"))
    errors_before = server.metric('contextflow_transport_errors_total{transport="grpc"')
    raw = RawSession(server.grpc_target)
    try:
        next(raw.replies)
        for request, code, field in cases:  # each refused, and the session goes on
            error = raw.ask(request).error
            assert (error.code, error.field if error.HasField("field") else None) == (code, field), error
            assert error.message
        assert server.metric('contextflow_transport_errors_total{transport="grpc"') == errors_before + len(cases)
        # a broken array is bad_frame: the error reply, then the stream ends with INVALID_ARGUMENT
        broken = _obs_proto(meta, state=pb.Tensor(dtype="<f4", shape=[8], data=b"\0" * 31))
        error = raw.ask(broken).error
        assert (error.code, error.field) == ("bad_frame", "data")
        with pytest.raises(grpc.RpcError) as ended:
            next(raw.replies)
        assert ended.value.code() is grpc.StatusCode.INVALID_ARGUMENT
        assert dict(ended.value.trailing_metadata())[ERROR_CODE_KEY] == "bad_frame"
    finally:
        raw.close()
    raw = RawSession(server.grpc_target)
    try:
        next(raw.replies)
        for dtype, shape in (("|O", [1]), ("<c8", [8]), ("what", [8])):
            reply = raw.ask(_obs_proto(meta, state=pb.Tensor(dtype=dtype, shape=shape, data=b"\0" * 64)))
            assert reply.error.code == "bad_frame", reply
            with pytest.raises(grpc.RpcError):
                next(raw.replies)
            raw.close()
            raw = RawSession(server.grpc_target)
            next(raw.replies)
    finally:
        raw.close()


def test_eight_sessions_across_both_transports_batch_together(server, meta):
    urls = [server.url, server.grpc_url] * 4
    clients = [ContextFlowClient(u) for u in urls]
    try:
        for i, c in enumerate(clients):
            c.set_demo(make_episode(meta, seed=30 + i))
        assert server.metric('contextflow_transport_sessions{transport="grpc"}') >= 4
        assert server.metric('contextflow_transport_sessions{transport="websocket"}') >= 4
        alone = [c.infer(make_obs(meta, i), seed=i) for i, c in enumerate(clients)]
        mixed = []
        for _ in range(5):  # 2 shared cores: a round may split; a batch of more than 4 holds both transports
            together, sizes = infer_together(clients, [{"obs": make_obs(meta, i), "seed": i} for i in range(8)])
            for i in range(8):
                np.testing.assert_allclose(together[i], alone[i], atol=TOL)
            mixed += [s for s in sizes if s > 4]
            if mixed:
                break
        assert mixed, f"websocket and gRPC requests never shared a model call: last sizes {sizes}"
    finally:
        for c in clients:
            c.close()


def test_chunk_executor_over_grpc(server, meta):
    from types import SimpleNamespace

    from test_server_roundtrip import test_chunk_executor_drives_a_client as drives_a_client

    drives_a_client(SimpleNamespace(url=server.grpc_url), meta)  # the websocket test's steps, over grpc://


def test_the_token_is_needed_over_grpc_too(tiny_ckpt, meta):
    srv = BothPorts(["--ckpt", str(tiny_ckpt), "--auth-token", "s3cret"])
    try:
        with pytest.raises(UnauthorizedError):
            ContextFlowClient(srv.grpc_url)
        with pytest.raises(UnauthorizedError):
            ContextFlowClient(srv.grpc_url, api_key="wrong")
        channel = grpc.insecure_channel(srv.grpc_target)
        stub = pb_grpc.ContextFlowStub(channel)
        assert stub.Health(pb.HealthRequest()).serving  # probes need no token
        with pytest.raises(grpc.RpcError) as refused:
            stub.Metadata(pb.MetadataRequest())
        assert refused.value.code() is grpc.StatusCode.UNAUTHENTICATED
        assert stub.Metadata(pb.MetadataRequest(), metadata=(("authorization", "Api-Key s3cret"),)).state_dim == 8
        channel.close()
        with ContextFlowClient(srv.grpc_url, api_key="s3cret") as client:  # the websocket token
            with pytest.raises(NoDemoError):
                client.infer(make_obs(meta, 0))
        assert srv.metric('contextflow_transport_errors_total{transport="grpc",code="unauthorized"}') == 3
    finally:
        assert srv.stop() == 0


def test_grpc_sessions_count_against_max_sessions_and_are_cut_when_idle(tiny_ckpt, meta):
    srv = BothPorts(["--ckpt", str(tiny_ckpt), "--max-sessions", "1", "--idle-timeout", "1"])
    try:
        from contextflow.client import OverloadedError, wire

        held = ContextFlowClient(srv.url)
        with pytest.raises(OverloadedError):
            ContextFlowClient(srv.grpc_url, backoff=wire.Backoff(attempts=1))
        held.close()
        assert wait_until(lambda: srv.metric("contextflow_sessions") == 0)
        raw = RawSession(srv.grpc_target)
        next(raw.replies)
        with pytest.raises(grpc.RpcError) as cut:  # nothing sent for 1 s
            next(raw.replies)
        assert cut.value.code() is grpc.StatusCode.UNAVAILABLE
        assert dict(cut.value.trailing_metadata())[ERROR_CODE_KEY] == "idle_timeout"
        raw.close()
        with ContextFlowClient(srv.grpc_url) as client:  # reconnects after its idle cut, demo re-sent
            client.set_demo(make_episode(meta, seed=3))
            first = client.infer(make_obs(meta, 0), seed=1)
            assert wait_until(lambda: srv.metric('contextflow_errors_total{code="idle_timeout"}') >= 2, timeout=10)
            np.testing.assert_array_equal(client.infer(make_obs(meta, 0), seed=1), first)
    finally:
        assert srv.stop() == 0


def test_sigterm_drains_grpc_sessions(tiny_ckpt, meta):
    srv = BothPorts(["--ckpt", str(tiny_ckpt)])
    raw = RawSession(srv.grpc_target)
    next(raw.replies)
    assert srv.stop() == 0  # an open, idle stream does not hold the drain up
    with pytest.raises(grpc.RpcError) as ended:
        next(raw.replies)
    assert ended.value.code() is grpc.StatusCode.UNAVAILABLE
    raw.close()


def test_the_base_client_imports_no_grpc():
    code = ("import sys, contextflow.client, contextflow.protocol; "
            "assert not [m for m in sys.modules if m.split('.')[0] in ('grpc', 'google')], 'grpc imported'")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


TLS_SCRIPT = r"""
import sys
from pathlib import Path
sys.path.insert(0, sys.argv[3])
import numpy as np
from conftest import make_episode, make_obs
from contextflow.client import ContextFlowClient
answers = []
for url in sys.argv[1:3]:
    with ContextFlowClient(url) as client:
        client.set_demo(make_episode(client.meta, seed=4))
        answers.append(client.infer(make_obs(client.meta, 0), seed=2))
assert np.array_equal(answers[0], answers[1])
print("same over", sys.argv[1].split(":")[0], "and", sys.argv[2].split(":")[0])
"""


def test_tls_serves_wss_and_grpcs_with_one_certificate(tiny_ckpt, tmp_path):
    cert, key = tmp_path / "cert.pem", tmp_path / "key.pem"
    made = subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1", "-subj",
                           "/CN=localhost", "-addext", "subjectAltName=DNS:localhost", "-keyout", str(key),
                           "-out", str(cert)], capture_output=True, timeout=60)
    if made.returncode != 0:
        unavailable(f"openssl could not make a certificate: {made.stderr.decode()[-500:]}")
    proc = subprocess.Popen([sys.executable, "-m", "contextflow.server.cli", "--ckpt", str(tiny_ckpt), "--port", "0",
                             "--grpc-port", "0", "--torch-threads", "1", "--tls-cert", str(cert), "--tls-key",
                             str(key)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        lines, ports = [], {}
        for line in proc.stdout:
            lines.append(line)
            found = re.search(r"(?:listening on (wss)://|(grpcs) listening on )[\d.]+:(\d+)", line)
            if found:
                ports[found.group(1) or found.group(2)] = found.group(3)
            if len(ports) == 2:
                break
        assert len(ports) == 2, "".join(lines)
        env = {**os.environ, "SSL_CERT_FILE": str(cert), "GRPC_DEFAULT_SSL_ROOTS_FILE_PATH": str(cert)}
        result = subprocess.run([sys.executable, "-c", TLS_SCRIPT, f"wss://localhost:{ports['wss']}",
                                 f"grpcs://localhost:{ports['grpcs']}", str(Path(__file__).parent)],
                                capture_output=True, text=True, timeout=120, env=env)
        assert result.returncode == 0, result.stdout + result.stderr
        assert "same over wss and grpcs" in result.stdout
    finally:
        proc.terminate()
        assert proc.wait(30) == 0
