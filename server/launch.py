"""Start `contextflow-serve` as a child process on a free port and wait until it listens: the one launcher of the
scripts, the benchmarks (bench/) and, from a shell, `python -m contextflow.server.launch`:

    read -r PID URL < <(python -m contextflow.server.launch --log serve.log -- --ckpt CKPT --torch-threads 1)
    ...                     # the server keeps running, its output in serve.log
    kill $PID
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

# what contextflow-serve prints once a port listens (server/cli.py announce)
LISTENING = {"ws": re.compile(r"^listening on (ws://\S+)"), "grpc": re.compile(r"^grpc listening on (\S+)")}


def start_server(args: list[str], **options) -> tuple[subprocess.Popen, str]:
    """-> (the process, its ws:// address); `args` and `options` as `start_server_urls`."""
    proc, urls = start_server_urls(args, **options)
    return proc, urls["ws"]


def start_server_urls(args: list[str], timeout: float = 180.0, echo: bool = True, env: dict[str, str] | None = None,
                      log_level: str | None = None, log: Path | str | None = None,
                      ) -> tuple[subprocess.Popen, dict[str, str]]:
    """-> (the process, its URLs once it listens: {"ws": "ws://HOST:PORT"}, and "grpc": "grpc://HOST:PORT" when
    `args` open the gRPC port: `--grpc-port 0`, a free one). `args` are contextflow-serve's flags; the port is always
    0 (free). `echo`: print its lines ("[server] ...") until it listens; later ones are read and dropped. `env`: more
    environment variables; `log_level`: its --log-level (flags in `args` win); `log`: a file that gets all of its
    output instead (nothing echoed). Raises RuntimeError when it exits or `timeout` s pass before it listens."""
    cmd = [sys.executable, "-m", "contextflow.server.cli", *(["--log-level", log_level] if log_level else []),
           *args, "--port", "0"]
    environ = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
    if log is None:
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=environ)
        lines = iter(proc.stdout)  # type: ignore[arg-type]
    else:
        with open(log, "w") as out:
            proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, text=True, env=environ)
        lines = _follow(Path(log), proc)
    wanted = {"ws", "grpc"} if "--grpc-port" in args else {"ws"}
    urls: dict[str, str] = {}
    seen: list[str] = []
    ready = threading.Event()

    def read() -> None:
        for line in lines:
            if ready.is_set():
                if log is not None:
                    return  # the file keeps the rest; a pipe is drained to the end so the server never blocks on it
                continue
            seen.append(line)
            if echo and log is None:
                print("[server]", line.rstrip(), flush=True)
            for name, pattern in LISTENING.items():
                if found := pattern.search(line):
                    urls[name] = found.group(1) if name == "ws" else f"grpc://{found.group(1)}"
            if wanted <= urls.keys():
                ready.set()
        ready.set()  # it exited

    threading.Thread(target=read, daemon=True).start()
    if ready.wait(timeout) and wanted <= urls.keys():
        return proc, urls
    proc.kill()
    proc.wait()
    where = f": see {log}" if log is not None else ": see its output above" if echo else ":\n" + "".join(seen)
    raise RuntimeError(f"contextflow-serve {' '.join(args)} did not start{where}")


def _follow(path: Path, proc: subprocess.Popen) -> Iterator[str]:
    """The lines of a file a running process writes, as they come, until it exits."""
    with open(path) as f:
        partial = ""
        while True:
            partial += f.readline()
            if partial.endswith("\n"):
                yield partial
                partial = ""
            elif proc.poll() is not None:
                yield from (partial + f.read()).splitlines(keepends=True)
                return
            else:
                time.sleep(0.05)


def stop_server(proc: subprocess.Popen, timeout: float = 30.0) -> None:
    proc.terminate()
    try:
        proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="Start contextflow-serve in the background on a free port; once it "
                                "listens, print 'PID WS_URL [GRPC_URL]' and leave it running (stop it: kill PID).",
                                usage="python -m contextflow.server.launch --log FILE [--timeout S] -- SERVE_FLAGS...")
    p.add_argument("--log", type=Path, required=True, help="the server's output goes here")
    p.add_argument("--timeout", type=float, default=180.0, help="seconds to wait for it to listen")
    p.add_argument("serve_flags", nargs=argparse.REMAINDER, help="contextflow-serve's flags (after --)")
    args = p.parse_args(argv)
    flags = args.serve_flags[1:] if args.serve_flags[:1] == ["--"] else args.serve_flags
    try:
        proc, urls = start_server_urls(flags, timeout=args.timeout, log=args.log)
    except RuntimeError as exc:
        print(exc, file=sys.stderr)
        return 1
    print(proc.pid, urls["ws"], *([urls["grpc"]] if "grpc" in urls else []), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
