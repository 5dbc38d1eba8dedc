"""Run the shipped `deploy/haproxy.cfg` on this machine in front of replicas on given ports: the same config, only
its addresses changed (the bind lines to 127.0.0.1 ports, one `server` line per replica). The tests and
`bench/replicas_bench.py` use it; by hand:

    python deploy/local_haproxy.py --port 8000 8001 8002    # replicas already listening on 8001, 8002
    python deploy/local_haproxy.py 8001 8002 --grpc 50052 50053   # and their gRPC ports (frontend: a free port)
"""

from __future__ import annotations

import argparse
import csv
import io
import shutil
import socket
import subprocess
import tempfile
import time
import urllib.request
from pathlib import Path

CONFIG = Path(__file__).resolve().parent / "haproxy.cfg"
FRONTEND_BIND, STATS_BIND, GRPC_BIND = "bind :8000", "bind :8404", "bind :50051 proto h2"
GRPC_FRONTEND, GRPC_BACKEND = "frontend contextflow_grpc", "backend grpc_replicas"


def find_haproxy() -> str | None:
    """The haproxy binary: on PATH, or in /usr/sbin (Debian's place, often off a non-root user's PATH)."""
    return shutil.which("haproxy") or shutil.which("haproxy", path="/usr/sbin:/usr/local/sbin")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def render_config(port: int, stats_port: int, replica_ports: list[int], grpc_port: int | None = None,
                  grpc_replica_ports: list[int] | None = None) -> str:
    """The shipped config with the frontends on 127.0.0.1:`port` / `stats_port` (and gRPC's on `grpc_port`) and
    each backend's example `server` lines replaced by r1..rN on 127.0.0.1:`replica_ports` (gRPC's: g1..gN on
    `grpc_replica_ports`, health-checked on the same replica's `replica_ports`). Without gRPC ports, the gRPC
    frontend and backend are left out."""
    text = CONFIG.read_text()
    for old in (FRONTEND_BIND, STATS_BIND, GRPC_BIND, GRPC_FRONTEND, GRPC_BACKEND):
        if old not in text:
            raise ValueError(f"{CONFIG}: expected a line {old!r}")
    text = text.replace(FRONTEND_BIND, f"bind 127.0.0.1:{port}").replace(STATS_BIND, f"bind 127.0.0.1:{stats_port}")
    text = text.replace(GRPC_BIND, f"bind 127.0.0.1:{grpc_port} proto h2")
    out: list[str] = []
    placed: set[str] = set()
    section = ""
    for line in text.splitlines(keepends=True):
        if line[:1].isalpha():  # a section header: global, defaults, frontend NAME, backend NAME
            section = line.strip()
        if grpc_port is None and section in (GRPC_FRONTEND, GRPC_BACKEND):
            continue
        if not line.lstrip().startswith("server "):
            out.append(line)
        elif section not in placed:
            indent = line[: len(line) - len(line.lstrip())]
            if section == GRPC_BACKEND:
                out += [f"{indent}server g{i + 1} 127.0.0.1:{g} proto h2 port {p} check-proto h1\n"
                        for i, (g, p) in enumerate(zip(grpc_replica_ports or [], replica_ports))]
            else:
                out += [f"{indent}server r{i + 1} 127.0.0.1:{p}\n" for i, p in enumerate(replica_ports)]
            placed.add(section)
    if not placed:
        raise ValueError(f"{CONFIG}: no `server` lines")
    return "".join(out)


class Balancer:
    """`haproxy -db` (foreground) on the rendered config. `.url` is the websocket URL robots connect to."""

    def __init__(self, replica_ports: list[int], port: int = 0, start_timeout: float = 20.0,
                 grpc_replica_ports: list[int] | None = None) -> None:
        haproxy = find_haproxy()
        if haproxy is None:
            raise FileNotFoundError("haproxy is not installed (Debian/Ubuntu: apt-get install -y haproxy)")
        self.port, self.stats_port = port or free_port(), free_port()
        self.url = f"ws://127.0.0.1:{self.port}"
        self.grpc_port = free_port() if grpc_replica_ports else None
        self.grpc_url = f"grpc://127.0.0.1:{self.grpc_port}" if self.grpc_port else None
        self._dir = tempfile.TemporaryDirectory(prefix="contextflow-haproxy-")
        self.config = Path(self._dir.name) / "haproxy.cfg"
        self.config.write_text(render_config(self.port, self.stats_port, replica_ports, self.grpc_port,
                                             grpc_replica_ports))
        self.log = Path(self._dir.name) / "haproxy.log"
        self._log_file = self.log.open("w")
        self.proc = subprocess.Popen([haproxy, "-db", "-f", str(self.config)], stdout=self._log_file,
                                     stderr=subprocess.STDOUT)
        self.names = [f"r{i + 1}" for i in range(len(replica_ports))]
        self.names += [f"g{i + 1}" for i in range(len(grpc_replica_ports or []))]
        if not self.wait_status({n: "UP" for n in self.names}, start_timeout):
            status = self.status() if self.proc.poll() is None else "exited"
            log = self.log.read_text()  # before stop() removes its folder
            self.stop()
            raise RuntimeError(f"haproxy did not see every replica up: {status}\n{log}")

    def status(self) -> dict[str, str]:
        """Replica name -> HAProxy's state of it (UP, DOWN, 'UP 1/2', MAINT, ...), from the stats page's CSV."""
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{self.stats_port}/stats;csv", timeout=5) as r:
                rows = csv.DictReader(io.StringIO(r.read().decode().lstrip("# ")))
                return {row["svname"]: row["status"] for row in rows if row["svname"] in self.names}
        except OSError:
            return {}

    def wait_status(self, want: dict[str, str], timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            now = self.status()
            if all(now.get(name) == state for name, state in want.items()):
                return True
            if self.proc.poll() is not None:
                return False
            time.sleep(0.1)
        return False

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._log_file.close()
        self._dir.cleanup()

    def __enter__(self) -> "Balancer":
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--port", type=int, default=8000, help="where robots connect (127.0.0.1)")
    ap.add_argument("replicas", type=int, nargs="+", help="ports of contextflow-serve replicas on 127.0.0.1")
    ap.add_argument("--grpc", type=int, nargs="+", help="their --grpc-port ports, in the same order")
    args = ap.parse_args()
    with Balancer(args.replicas, port=args.port, grpc_replica_ports=args.grpc) as lb:
        print(f"listening on {lb.url}{' and ' + lb.grpc_url if lb.grpc_url else ''} "
              f"(stats: http://127.0.0.1:{lb.stats_port}/stats); Ctrl-C stops", flush=True)
        try:
            lb.proc.wait()
        except KeyboardInterrupt:
            pass


if __name__ == "__main__":
    main()
