"""server/launch.py, the one launcher of scripts and benchmarks: from a shell it leaves a server listening with its
output in a file and prints where; a server that exits before it listens is an error that shows its output."""

from __future__ import annotations

import os
import subprocess
import sys
import time
import urllib.request

import pytest

from contextflow.server.launch import start_server_urls


def gone(pid: int, timeout: float = 30.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return True
        time.sleep(0.1)
    return False


def test_a_shell_gets_the_pid_and_urls_of_a_server_left_running(tmp_path):
    log = tmp_path / "serve.log"
    done = subprocess.run([sys.executable, "-m", "contextflow.server.launch", "--log", str(log), "--",
                           "--preset", "tiny", "--torch-threads", "1", "--grpc-port", "0"],
                          capture_output=True, text=True, timeout=180)
    assert done.returncode == 0, done.stderr
    pid, ws, grpc = done.stdout.split()
    try:
        assert ws.startswith("ws://127.0.0.1:") and grpc.startswith("grpc://127.0.0.1:")
        with urllib.request.urlopen(ws.replace("ws://", "http://") + "/healthz", timeout=30) as reply:
            assert reply.status == 200
        assert f"listening on {ws}" in log.read_text()
    finally:
        os.kill(int(pid), 15)
    assert gone(int(pid))
    assert "server stopped" in log.read_text()


def test_a_server_that_exits_before_listening_is_an_error_with_its_output():
    with pytest.raises(RuntimeError, match="did not start") as exc:
        start_server_urls(["--no-such-flag"], echo=False, timeout=120)
    assert "--no-such-flag" in str(exc.value) and "unrecognized arguments" in str(exc.value)
