"""Server fixtures: a real `contextflow-serve` process on 127.0.0.1 (port 0) serving a saved tiny checkpoint, the
same weights loaded in-process to compare answers with, and small synthetic demos and observations."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest

# MuJoCo picks its GL backend when it is first imported (mink and gym-aloha import it at a test module's
# collection): headless EGL, as the sim drivers set it, before any test module is imported
os.environ.setdefault("MUJOCO_GL", "egl")

from contextflow.protocol import Episode  # noqa: E402

START_TIMEOUT_S = 120.0

# .ci/run sets CONTEXTFLOW_CI=1: a missing tool is then a failure, not a skip (`unavailable`), and the run fails when
# a test of MUST_RUN_IN_CI skipped for any reason (pytest_sessionfinish below). Every run ends with the skip count
# and reasons (pytest_terminal_summary).
IN_CI = os.environ.get("CONTEXTFLOW_CI") == "1"
MUST_RUN_IN_CI = ("test_deploy_haproxy.py", "test_deploy_k8s.py", "test_grpc.py", "test_grpc_node.py",
                  "test_recipe.py", "test_quickstart.py", "test_sim_libero.py", "test_model_localize.py",
                  "test_aloha_quickstart.py", "test_aloha_pipeline.py", "test_report.py")


def unavailable(reason: str):
    """A tool or package a test needs is missing: outside CI the test skips saying why; in CI (CONTEXTFLOW_CI=1,
    where .ci/run installs them) it fails."""
    if IN_CI:
        pytest.fail(f"CONTEXTFLOW_CI=1 and {reason}", pytrace=False)
    pytest.skip(reason)


def _skip_reason(report) -> str:
    longrepr = report.longrepr
    return str(longrepr[2] if isinstance(longrepr, tuple) else longrepr).removeprefix("Skipped: ")


def pytest_terminal_summary(terminalreporter):
    from collections import Counter

    skipped = terminalreporter.stats.get("skipped", [])
    reasons = Counter(_skip_reason(r) for r in skipped)
    terminalreporter.write_sep("-", f"{len(skipped)} skipped" + ("" if IN_CI else " (outside CI: CONTEXTFLOW_CI unset)"))
    for reason, n in reasons.most_common():
        terminalreporter.write_line(f"{n:4d} x {reason[:300]}")


def pytest_sessionfinish(session, exitstatus):
    if not IN_CI:
        return
    reporter = session.config.pluginmanager.get_plugin("terminalreporter")
    stats = reporter.stats if reporter is not None else {}
    must = [r for r in stats.get("skipped", []) if Path(str(r.nodeid).split("::")[0]).name in MUST_RUN_IN_CI]
    if must:
        if reporter is not None:
            reporter.ensure_newline()
            reporter.write_sep("=", f"CONTEXTFLOW_CI=1: {len(must)} tests skipped that CI must run", red=True)
            for r in must:
                reporter.write_line(f"{r.nodeid}: {_skip_reason(r)[:300]}")
        session.exitstatus = pytest.ExitCode.TESTS_FAILED


class ServerProcess:
    """`python -m contextflow.server.cli ARGS --port 0`; `.url` once it printed 'listening on ws://HOST:PORT'.
    `launcher` replaces `-m contextflow.server.cli` with a script that runs the same server's main (e.g.
    tests/count_model_entries.py RECORD, which counts who is inside the model)."""

    def __init__(self, args: list[str], port: int = 0, launcher: list[str] | None = None) -> None:
        # One intra-op thread: the test process shares the 2 cores, and 2 spinning torch threads collapse there.
        self.args = [*args, "--port", str(port), "--torch-threads", "1"]
        self.proc = subprocess.Popen(
            [sys.executable, *(launcher or ["-m", "contextflow.server.cli"]), *self.args],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )
        self.output: list[str] = []
        self._listening = threading.Event()
        self.url = ""
        self.port = 0
        threading.Thread(target=self._read, daemon=True).start()
        if not self._listening.wait(START_TIMEOUT_S) or not self.url:
            self.proc.kill()
            raise RuntimeError("server did not start:\n" + "".join(self.output))

    def _read(self) -> None:
        for line in self.proc.stdout:  # drain continuously so the server never blocks on a full pipe
            self.output.append(line)
            found = re.search(r"listening on (ws://[\d.]+:(\d+))", line)
            if found:
                self.url, self.port = found.group(1), int(found.group(2))
                self._listening.set()
        self._listening.set()

    @property
    def http(self) -> str:
        return self.url.replace("ws://", "http://")

    def get(self, path: str) -> tuple[int, str]:
        try:
            with urllib.request.urlopen(self.http + path, timeout=10) as r:
                return r.status, r.read().decode()
        except urllib.error.HTTPError as e:
            return e.code, e.read().decode()

    def metric(self, name: str) -> float:
        """Sum of the samples whose name+labels start with `name`, e.g. 'contextflow_errors_total{code="no_demo"}'."""
        _, text = self.get("/metrics")
        return sum(float(line.rsplit(" ", 1)[1]) for line in text.splitlines() if line.startswith(name))

    def stop(self, timeout: float = 30.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        return self.proc.wait(timeout)

    def log(self) -> str:
        return "".join(self.output)


@pytest.fixture(scope="module")
def one_torch_thread():
    """2 shared cores: one torch thread per process is several times faster than two fighting ones. Modules that
    train or run models in-process use it: pytestmark = pytest.mark.usefixtures("one_torch_thread")."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="session")
def tiny_policy():
    from contextflow.model import build_policy

    return build_policy("tiny", seed=1234)  # not the server's default seed: answers must come from the checkpoint


@pytest.fixture(scope="session")
def tiny_ckpt(tiny_policy, tmp_path_factory) -> Path:
    from contextflow.model import save_checkpoint

    path = tmp_path_factory.mktemp("ckpt") / "tiny"
    save_checkpoint(tiny_policy, path)
    return path


@pytest.fixture(scope="session")
def meta(tiny_policy):
    from contextflow.server.app import metadata_for
    from contextflow.server.config import ServerConfig
    from contextflow.server.loading import LoadedPolicy

    return metadata_for(LoadedPolicy(tiny_policy, "trained", "tiny test checkpoint", "fp32"), ServerConfig())


def infer_together(clients: list, requests: list[dict]) -> tuple[list, list]:
    """Every client sends its infer request (kwargs of client.infer) at the same moment, from its own thread behind
    a barrier, so the server can batch them -> (actions per client, the batch size each reply reports)."""
    n = len(clients)
    together: list = [None] * n
    sizes: list = [0] * n
    barrier = threading.Barrier(n)

    def run(i: int) -> None:
        barrier.wait()
        together[i] = clients[i].infer(**requests[i])
        sizes[i] = clients[i].server_timing["batch_size"]

    threads = [threading.Thread(target=run, args=(i,)) for i in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return together, sizes


def make_episode(meta, seed: int, steps: int = 40, image_side: int | None = None) -> Episode:
    """A synthetic demo in robot units; images at `image_side` (default: the model's size)."""
    rng = np.random.default_rng(seed)
    h, w = (image_side, image_side) if image_side else meta.image_size
    return Episode(
        images={cam: rng.integers(0, 256, (steps, h, w, 3), dtype=np.uint8) for cam in meta.cameras},
        state=rng.normal(size=(steps, meta.state_dim)).astype(np.float32),
        actions=rng.normal(size=(steps, meta.action_dim)).astype(np.float32),
        prompt=f"task number {seed}",
    )


def make_obs(meta, seed: int, prompt: str | None = None) -> dict:
    rng = np.random.default_rng(1000 + seed)
    h, w = meta.image_size
    obs = {
        "images": {cam: rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for cam in meta.cameras},
        "state": rng.normal(size=meta.state_dim).astype(np.float32),
    }
    if prompt is not None:
        obs["prompt"] = prompt
    return obs


def expected_actions(policy, meta, episode: Episode, obs: dict, seed: int) -> np.ndarray:
    """What the in-process model answers for this demo, observation and noise seed (the server's preprocessing)."""
    from contextflow.protocol import parse_episode, parse_observation

    demo = parse_episode(episode.to_wire(), meta)
    cache = policy.encode_demo(demo.to_wire())
    o = parse_observation(obs, meta).to_model(demo.prompt)
    return policy.sample_actions([o], [cache], noise=policy.make_noise([seed]))[0]


@pytest.fixture(scope="session")
def episode_file(meta, tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("demo") / "default_demo.npz"
    make_episode(meta, seed=99).save(path)
    return path


def wait_until(predicate, timeout: float = 10.0, interval: float = 0.02) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(interval)
    return predicate()
