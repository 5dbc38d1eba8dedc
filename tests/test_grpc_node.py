"""A client in another language, generated from protocol/contextflow.proto alone (Node: @grpc/grpc-js and
@grpc/proto-loader, tests/node_grpc/), does Health, set_demo, infer, a refused infer and reset against a real
server, and gets the actions our Python client gets for the same demo and observation. Skipped where node or npm
is missing or `npm ci` cannot install (no registry)."""

from __future__ import annotations

import base64
import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from conftest import unavailable, wait_until

pytest.importorskip("grpc")

from contextflow.client import ContextFlowClient  # noqa: E402
from contextflow.protocol import Episode  # noqa: E402
from test_grpc import BothPorts  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
NODE_DIR = ROOT / "tests" / "node_grpc"


@pytest.fixture(scope="module")
def node_client(tmp_path_factory) -> Path:
    """client.js with its locked dependencies installed by `npm ci` in a temporary folder."""
    node, npm = shutil.which("node"), shutil.which("npm")
    if not node or not npm:
        unavailable("node and npm are needed for the Node gRPC client (tests/node_grpc/; apt-get install nodejs npm)")
    work = tmp_path_factory.mktemp("node_grpc")
    for name in ("package.json", "package-lock.json", "client.js"):
        shutil.copy(NODE_DIR / name, work / name)
    try:
        result = subprocess.run([npm, "ci", "--no-audit", "--no-fund", "--ignore-scripts"], cwd=work,
                                capture_output=True, text=True, timeout=300)
    except subprocess.TimeoutExpired:
        unavailable("npm ci took over 300 s (no registry?)")
    if result.returncode != 0:
        unavailable(f"npm ci failed (no registry?):\n{result.stdout[-2000:]}\n{result.stderr[-2000:]}")
    return work / "client.js"


def same_inputs(meta) -> tuple[Episode, dict]:
    """The demo and observation client.js builds (exact binary fractions, so both languages make the same bits)."""
    h, w = meta.image_size
    spec = meta.demo_spec

    def pixels(cam: int, shape: tuple) -> np.ndarray:
        return ((np.arange(int(np.prod(shape))) * 7 + cam * 13) % 256).astype(np.uint8).reshape(shape)

    def matrix(rows: int, cols: int, f) -> np.ndarray:
        return f(np.arange(rows * cols, dtype=np.float64)).astype(np.float32).reshape(rows, cols)

    episode = Episode(
        images={cam: pixels(c, (spec.frames, h, w, 3)) for c, cam in enumerate(meta.cameras)},
        state=matrix(spec.states, meta.state_dim, lambda i: ((i % 17) - 8) / 8),
        actions=matrix(spec.actions, meta.action_dim, lambda i: ((i % 13) - 6) / 8),
        prompt="node says hello",
    )
    obs = {"images": {cam: pixels(c, (h, w, 3)) for c, cam in enumerate(meta.cameras)},
           "state": matrix(1, meta.state_dim, lambda i: (i - 4) / 4)[0]}
    return episode, obs


@pytest.mark.parametrize("token", [None, "n0de-token"])
def test_node_client_from_the_proto_alone(node_client, tiny_ckpt, meta, token):
    srv = BothPorts(["--ckpt", str(tiny_ckpt), *(["--auth-token", token] if token else [])])
    try:
        result = subprocess.run(["node", str(node_client), srv.grpc_target, str(ROOT / "protocol" / "contextflow.proto"),
                                 *([token] if token else [])], capture_output=True, text=True, timeout=120)
        assert result.returncode == 0, result.stdout + result.stderr
        report = json.loads(result.stdout.strip().splitlines()[-1])
        assert report["health"] == "ok" and report["protocol"] == "contextflow/1"
        assert len(report["demo_id"]) == 64 and report["cached"] is False
        assert report["dtype"] == "<f4" and report["shape"] == [meta.action_horizon, meta.action_dim]
        assert report["finite"] and report["batch_size"] == 1
        assert report["bad"] == ["invalid_field", "state"]
        assert report["reset"] is True and report["no_demo"] == ["no_demo", "demo"]
        node_actions = np.frombuffer(base64.b64decode(report["actions_b64"]), "<f4").reshape(report["shape"])
        episode, obs = same_inputs(meta)
        with ContextFlowClient(srv.url, api_key=token) as client:  # the websocket transport, same server
            reply = client.set_demo(episode)
            assert reply["cached"] and reply["demo_id"] == report["demo_id"]  # the same demo, byte for byte
            np.testing.assert_array_equal(client.infer(obs, seed=3), node_actions)
        assert wait_until(lambda: srv.metric('contextflow_transport_requests_total{transport="grpc",op="infer"}') == 3)
    finally:
        assert srv.stop() == 0
