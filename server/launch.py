"""Start `contextflow-serve` as a child process on a free port and wait until it listens (scripts, benchmarks)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time


def start_server(args: list[str], timeout: float = 180.0, echo: bool = True) -> tuple[subprocess.Popen, str]:
    """-> (the process, its ws:// address). `args` are contextflow-serve's flags; the port is always 0 (free)."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "contextflow.server.cli", *args, "--port", "0"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    deadline = time.monotonic() + timeout
    for line in proc.stdout:  # type: ignore[union-attr]
        if echo:
            print("[server]", line.rstrip())
        found = re.search(r"listening on (ws://\S+)", line)
        if found:
            return proc, found.group(1)
        if time.monotonic() > deadline:
            break
    proc.kill()
    raise RuntimeError("contextflow-serve did not start" + (": see its output above" if echo else ""))


def stop_server(proc: subprocess.Popen, timeout: float = 30.0) -> None:
    proc.terminate()
    try:
        proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
