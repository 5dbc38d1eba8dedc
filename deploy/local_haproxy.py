"""Run the shipped `deploy/haproxy.cfg` on this machine in front of replicas on given ports: the same config, only
its addresses changed (the bind lines to 127.0.0.1 ports, one `server` line per replica). The tests and
`bench/replicas_bench.py` use it; by hand:

    python deploy/local_haproxy.py --port 8000 8001 8002    # replicas already listening on 8001, 8002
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
FRONTEND_BIND, STATS_BIND = "bind :8000", "bind :8404"


def find_haproxy() -> str | None:
    """The haproxy binary: on PATH, or in /usr/sbin (Debian's place, often off a non-root user's PATH)."""
    return shutil.which("haproxy") or shutil.which("haproxy", path="/usr/sbin:/usr/local/sbin")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def render_config(port: int, stats_port: int, replica_ports: list[int]) -> str:
    """The shipped config with the frontends on 127.0.0.1:`port` / `stats_port` and its example `server` lines
    replaced by r1..rN on 127.0.0.1:`replica_ports`."""
    text = CONFIG.read_text()
    for old in (FRONTEND_BIND, STATS_BIND):
        if old not in text:
            raise ValueError(f"{CONFIG}: expected a line {old!r}")
    text = text.replace(FRONTEND_BIND, f"bind 127.0.0.1:{port}").replace(STATS_BIND, f"bind 127.0.0.1:{stats_port}")
    out: list[str] = []
    placed = False
    for line in text.splitlines(keepends=True):
        if not line.lstrip().startswith("server "):
            out.append(line)
        elif not placed:
            indent = line[: len(line) - len(line.lstrip())]
            out += [f"{indent}server r{i + 1} 127.0.0.1:{p}\n" for i, p in enumerate(replica_ports)]
            placed = True
    if not placed:
        raise ValueError(f"{CONFIG}: no `server` lines")
    return "".join(out)


class Balancer:
    """`haproxy -db` (foreground) on the rendered config. `.url` is the websocket URL robots connect to."""

    def __init__(self, replica_ports: list[int], port: int = 0, start_timeout: float = 20.0) -> None:
        haproxy = find_haproxy()
        if haproxy is None:
            raise FileNotFoundError("haproxy is not installed (Debian/Ubuntu: apt-get install -y haproxy)")
        self.port, self.stats_port = port or free_port(), free_port()
        self.url = f"ws://127.0.0.1:{self.port}"
        self._dir = tempfile.TemporaryDirectory(prefix="contextflow-haproxy-")
        self.config = Path(self._dir.name) / "haproxy.cfg"
        self.config.write_text(render_config(self.port, self.stats_port, replica_ports))
        self.log = Path(self._dir.name) / "haproxy.log"
        self._log_file = self.log.open("w")
        self.proc = subprocess.Popen([haproxy, "-db", "-f", str(self.config)], stdout=self._log_file,
                                     stderr=subprocess.STDOUT)
        self.names = [f"r{i + 1}" for i in range(len(replica_ports))]
        if not self.wait_status({n: "UP" for n in self.names}, start_timeout):
            status = self.status() if self.proc.poll() is None else "exited"
            self.stop()
            raise RuntimeError(f"haproxy did not see every replica up: {status}\n{self.log.read_text()}")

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
    args = ap.parse_args()
    with Balancer(args.replicas, port=args.port) as lb:
        print(f"listening on {lb.url} (stats: http://127.0.0.1:{lb.stats_port}/stats); Ctrl-C stops", flush=True)
        try:
            lb.proc.wait()
        except KeyboardInterrupt:
            pass


if __name__ == "__main__":
    main()
