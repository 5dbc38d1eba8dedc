"""Hostile load against a real `contextflow-serve` (issue 24): what a cached demo really costs against what the
cache counts, and benign throughput with and without poisoned neighbours. Prints ratios; the last line matters.

    python -m bench.hostile_bench [--preset tiny] [--demos 3000] [--budget-mib 16] [--seconds 3]

(a) distinct demos (one subsampled demo under N prompts) into a server with a large budget (nothing evicted):
    RSS per demo against the counted bytes per demo; then into a server with --budget-mib: RSS growth against
    the budget after about 3x the budget's worth of demos.
(b) four benign sessions inferring as fast as they can, alone and beside four poisoned ones (a demo of 3e38
    states, then an infer every 10 ms), alternating phases of --seconds: benign answers per second, and the ratio.
(c) fair share (issue 37): one robot in a closed loop (seeded infer), alone and beside 4 clients that loop as fast
    as they can on something cheap, in a process of their own (`--loop KIND`): a normal infer (the baseline),
    an infer after a refused demo (every reply `no_demo`), `reset`, `GET /healthz` on keep-alive connections, and
    the same over gRPC (the robot then on gRPC too). A loop whose connection is closed reconnects at once.
    --fair-rounds rounds of alone then beside, --fair-seconds each (drift on a shared machine hits both sides):
    the robot's answers/s beside / alone, with the loops' replies/s and the CPU the loops and the server used.

    python -m bench.hostile_bench --only fair [--fair-seconds 4 --fair-rounds 3] [--loops reset,grpc-reset] [--serve-flags "..."]
"""

from __future__ import annotations

import argparse
import os
import sys
import threading
import time
from pathlib import Path

import numpy as np
from websockets.sync.client import connect

from bench.serve_bench import QUIET
from contextflow.client import ContextFlowClient
from contextflow.protocol import Episode, Metadata, make_set_demo, packb, parse_episode, unpackb
from contextflow.server.launch import start_server, start_server_urls, stop_server

ROOT = Path(__file__).resolve().parents[1]


def cpu_s(pid: int) -> float:
    """A process's user + system CPU seconds so far (all its threads)."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def rss(pid: int) -> int:
    with open(f"/proc/{pid}/status") as f:
        return next(int(line.split()[1]) * 1024 for line in f if line.startswith("VmRSS:"))


def metric(url: str, name: str) -> float:
    import urllib.request

    with urllib.request.urlopen(url.replace("ws://", "http://") + "/metrics", timeout=10) as r:
        text = r.read().decode()
    return sum(float(line.rsplit(" ", 1)[1]) for line in text.splitlines() if line.startswith(name))


def demo(meta: Metadata, seed: int, state_scale: float | None = None) -> Episode:
    rng = np.random.default_rng(seed)
    h, w = meta.image_size
    state = rng.normal(size=(40, meta.state_dim)).astype(np.float32)
    return Episode(images={c: rng.integers(0, 256, (40, h, w, 3), dtype=np.uint8) for c in meta.cameras},
                   state=state if state_scale is None else np.full_like(state, state_scale),
                   actions=rng.normal(size=(40, meta.action_dim)).astype(np.float32), prompt=f"task {seed}")


def obs(meta: Metadata, seed: int) -> dict:
    rng = np.random.default_rng(1000 + seed)
    h, w = meta.image_size
    return {"images": {c: rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for c in meta.cameras},
            "state": rng.normal(size=meta.state_dim).astype(np.float32)}


def fill(url: str, pid: int, meta: Metadata, n: int) -> tuple[int, float]:
    """Send n distinct demos (20 first, to warm the path) -> (RSS growth over the n, counted cache bytes)."""
    episode = parse_episode(demo(meta, 7).to_wire(), meta)
    with connect(url, compression=None, max_size=None) as ws:
        ws.recv()
        for i in range(n + 20):
            if i == 20:
                before = rss(pid)
            episode.prompt, episode._hash = f"distinct demo {i}", None
            ws.send(packb(make_set_demo(episode)))
            assert unpackb(ws.recv(timeout=60))["ok"]
        return rss(pid) - before, metric(url, "contextflow_demo_cache_bytes")


def cache_section(args: argparse.Namespace, meta: Metadata) -> None:
    # no request budget: one session sends its demos as fast as the server takes them (memory, not rate)
    proc, url = start_server(["--preset", args.preset, "--torch-threads", "1", "--cache-bytes", str(2**40),
                              "--session-rate", "0"], **QUIET)
    try:
        n = args.demos // 3
        grown, counted = fill(url, proc.pid, meta, n)
        counted_per = counted / (n + 20)
        print(f"(a) no eviction, {n} demos: RSS {grown / n / 1024:.1f} KiB per demo, counted "
              f"{counted_per / 1024:.1f} KiB: real / counted = {grown / n / counted_per:.2f}")
    finally:
        stop_server(proc)
    budget = args.budget_mib * 2**20
    proc, url = start_server(["--preset", args.preset, "--torch-threads", "1", "--cache-bytes", str(budget),
                              "--session-rate", "0"], **QUIET)
    try:
        grown, counted = fill(url, proc.pid, meta, args.demos)
        print(f"(a) budget {args.budget_mib} MiB, {args.demos} demos ({metric(url, 'contextflow_demo_cache_evictions_total'):.0f}"
              f" evicted): RSS grew {grown / 2**20:.1f} MiB, counted {counted / 2**20:.1f} MiB, pool "
              f"{metric(url, 'contextflow_demo_cache_pool_bytes') / 2**20:.1f} MiB: RSS growth / budget = "
              f"{grown / budget:.2f}")
    finally:
        stop_server(proc)


def throughput_section(args: argparse.Namespace, meta: Metadata) -> float:
    proc, url = start_server(["--preset", args.preset, "--torch-threads", "1"], **QUIET)
    stop, active = threading.Event(), threading.Event()
    counts = [0] * 4

    def benign(i: int) -> None:
        with ContextFlowClient(url) as c:
            c.set_demo(demo(meta, i))
            o = obs(meta, i)
            while not stop.is_set():
                c.infer(o)
                counts[i] += 1

    def poisoned(i: int) -> None:
        with connect(url, compression=None, max_size=None) as ws:
            ws.recv()
            ws.send(packb({"op": "set_demo", "demo": demo(meta, 10 + i, state_scale=3e38).to_wire()}))
            ws.recv(timeout=60)
            frame = packb(obs(meta, 10 + i))
            while not stop.is_set():
                if active.wait(0.05):
                    ws.send(frame)
                    ws.recv(timeout=60)
                    time.sleep(0.01)

    threads = [threading.Thread(target=benign, args=(i,)) for i in range(4)]
    threads += [threading.Thread(target=poisoned, args=(i,)) for i in range(4)]
    try:
        for t in threads:
            t.start()
        while sum(counts) < 20:
            time.sleep(0.1)
        rates: dict[bool, list[float]] = {False: [], True: []}
        for phase in range(6):
            with_poison = phase % 2 == 1
            (active.set if with_poison else active.clear)()
            time.sleep(0.3)
            start = sum(counts)
            time.sleep(args.seconds)
            rates[with_poison].append((sum(counts) - start) / args.seconds)
        alone, beside = np.mean(rates[False]), np.mean(rates[True])
        print(f"(b) benign answers/s: alone {alone:.1f}, beside 4 poisoned sessions {beside:.1f}")
        return beside / alone
    finally:
        stop.set()
        active.set()
        for t in threads:
            t.join(timeout=60)
        stop_server(proc)


# ------------------------------------------------------------------ (c) fair share (issue 37)

LOOPS = ("infer", "refused", "reset", "healthz", "grpc-refused", "grpc-reset", "grpc-health")
LOOP_CLIENTS = 4


class Gate:
    """The loops' switch, worked by the parent over stdin (`go`, `pause`, `quit`): a loop sends while it is open."""

    def __init__(self) -> None:
        self._open = threading.Event()
        self.quit = False

    def wait(self) -> bool:
        """Block while paused; False once quitting."""
        self._open.wait()
        return not self.quit

    def set(self, command: str) -> None:
        self.quit = self.quit or command == "quit"
        (self._open.clear if command == "pause" else self._open.set)()


def _ws_loop(url: str, meta: Metadata, kind: str, i: int, gate: Gate, counts: dict) -> None:
    """One looping websocket client: set up its session, then send `kind` requests back to back; a closed
    connection is reopened at once (a retrying robot whose loop ignores errors)."""
    from websockets.exceptions import ConnectionClosed

    while not gate.quit:
        try:
            with connect(url, compression=None, max_size=None, open_timeout=30) as ws:
                ws.recv()
                if kind == "infer":
                    ws.send(packb(make_set_demo(parse_episode(demo(meta, 20 + i).to_wire(), meta))))
                    ws.recv(timeout=60)
                elif kind == "refused":  # refused (3e38 states): every infer after it is `no_demo`
                    ws.send(packb({"op": "set_demo", "demo": demo(meta, 20 + i, state_scale=3e38).to_wire()}))
                    ws.recv(timeout=60)
                frame = packb({"op": "reset"}) if kind == "reset" else packb(obs(meta, 20 + i))
                while gate.wait():
                    ws.send(frame)
                    ws.recv(timeout=60)
                    counts["replies"] += 1
        except (ConnectionClosed, OSError, TimeoutError):
            counts["closed"] += 1


def _healthz_loop(url: str, gate: Gate, counts: dict) -> None:
    import http.client
    from urllib.parse import urlparse

    u = urlparse(url)
    conn = http.client.HTTPConnection(u.hostname, u.port, timeout=30)
    while gate.wait():
        try:
            conn.request("GET", "/healthz")  # keep-alive asked; a server that closes is reconnected to at once
            conn.getresponse().read()
            counts["replies"] += 1
        except (OSError, http.client.HTTPException):
            counts["closed"] += 1
            conn.close()


def _grpc_loop(target: str, meta: Metadata, kind: str, i: int, gate: Gate, counts: dict) -> None:
    import queue

    import grpc

    from contextflow.protocol import contextflow_pb2 as pb
    from contextflow.protocol import contextflow_pb2_grpc as pb_grpc
    from contextflow.protocol.grpc_wire import request_proto

    while not gate.quit:
        channel = grpc.insecure_channel(target)
        stub = pb_grpc.ContextFlowStub(channel)
        try:
            if kind == "grpc-health":
                while gate.wait():
                    stub.Health(pb.HealthRequest(), timeout=30)
                    counts["replies"] += 1
                continue
            requests: queue.Queue = queue.Queue()
            replies = stub.Session(iter(requests.get, None))
            next(replies)  # metadata
            if kind == "grpc-refused":
                requests.put(request_proto({"op": "set_demo", "demo": demo(meta, 20 + i, state_scale=3e38).to_wire()}))
                next(replies)
            request = request_proto({"op": "reset"} if kind == "grpc-reset" else obs(meta, 20 + i))
            while gate.wait():
                requests.put(request)
                next(replies)
                counts["replies"] += 1
            requests.put(None)
        except (grpc.RpcError, StopIteration):
            counts["closed"] += 1
        finally:
            channel.close()


def run_loops(args: argparse.Namespace, meta: Metadata) -> None:
    """`--loop KIND` (a process of its own): LOOP_CLIENTS clients, paused until the parent says `go` on stdin;
    after `quit`, one line of counts."""
    import json

    gate = Gate()
    counts = [{"replies": 0, "closed": 0} for _ in range(LOOP_CLIENTS)]

    def one(i: int) -> None:
        if args.loop == "healthz":
            _healthz_loop(args.ws, gate, counts[i])
        elif args.loop.startswith("grpc-"):
            _grpc_loop(args.grpc, meta, args.loop, i, gate, counts[i])
        else:
            _ws_loop(args.ws, meta, args.loop, i, gate, counts[i])

    for i in range(LOOP_CLIENTS):
        threading.Thread(target=one, args=(i,), daemon=True).start()
    print("ready", flush=True)
    for line in sys.stdin:
        gate.set(line.strip())
        if gate.quit:
            break
    print(json.dumps({k: sum(c[k] for c in counts) for k in ("replies", "closed")}), flush=True)
    os._exit(0)  # blocked calls (a throttled read) need not finish


class Robot:
    """One robot in a closed loop (seeded infer) on its own thread: answers counted, model ms kept per answer."""

    def __init__(self, url: str, meta: Metadata) -> None:
        self.client = ContextFlowClient(url)
        self.client.set_demo(demo(meta, 1))
        self.answers, self.errors, self.infer_ms = 0, 0, []
        self._stop = threading.Event()
        self._obs = obs(meta, 1)
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                self.client.infer(self._obs, seed=0)
                self.answers += 1
                self.infer_ms.append(self.client.server_timing["infer_ms"])
            except Exception:  # counted, not hidden: a robot that gets errors is not served
                self.errors += 1
                time.sleep(0.01)

    def phase(self, seconds: float) -> tuple[float, float]:
        """(answers/s, median model ms) over the next `seconds`."""
        answers, n = self.answers, len(self.infer_ms)
        time.sleep(seconds)
        ms = self.infer_ms[n:]
        return (self.answers - answers) / seconds, float(np.median(ms)) if ms else float("nan")

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=60)
        self.client.close()


def fair_section(args: argparse.Namespace, meta: Metadata) -> float:
    import json
    import shlex
    import subprocess

    proc, urls = start_server_urls(["--preset", args.preset, "--torch-threads", "1", "--grpc-port", "0",
                                    *shlex.split(args.serve_flags)], **QUIET)
    robots: dict[str, Robot] = {}
    errors: dict[str, int] = {}
    worst, seconds, rounds = float("inf"), args.fair_seconds, args.fair_rounds
    try:
        print(f"(c) one robot (the loops' transport), alone and beside {LOOP_CLIENTS} clients looping in a process "
              f"of their own: {rounds} x ({seconds:g} s alone, {seconds:g} s beside); CPU in cores while beside")
        print(f"    {'loop':<13} {'loop replies/s':>14} {'closed':>6} {'CPU: loops':>10} {'server':>6} "
              f"{'alone/s':>8} {'beside/s':>8} {'model ms':>14} {'ratio':>6}")
        for kind in [k for k in args.loops.split(",") if k]:
            transport = "grpc" if kind.startswith("grpc-") else "ws"
            if transport not in robots:
                for other in list(robots):  # one robot at a time: the other's loop would share the model
                    errors[other] = robots[other].errors
                    robots.pop(other).close()
                robots[transport] = Robot(urls[transport], meta)
                robots[transport].phase(1.0)  # warm
            robot = robots[transport]
            child = subprocess.Popen([sys.executable, "-m", "bench.hostile_bench", "--preset", args.preset, "--loop",
                                      kind, "--ws", urls["ws"], "--grpc", urls["grpc"].removeprefix("grpc://")],
                                     cwd=ROOT, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
            assert child.stdout.readline().strip() == "ready"

            def say(command: str) -> None:
                child.stdin.write(command + "\n")
                child.stdin.flush()

            alone, beside, cpu = [], [], np.zeros(2)
            for _ in range(rounds):
                alone.append(robot.phase(seconds))
                say("go")
                time.sleep(0.3)  # the loops get going
                before = np.array([cpu_s(child.pid), cpu_s(proc.pid)])
                beside.append(robot.phase(seconds))
                cpu += np.array([cpu_s(child.pid), cpu_s(proc.pid)]) - before
                say("pause")
                time.sleep(0.3)
            say("quit")
            counts = json.loads(child.stdout.readline())
            child.wait()
            (a, a_ms), (b, b_ms) = np.mean(alone, axis=0), np.mean(beside, axis=0)
            ratio = b / a if a else float("nan")
            if kind != "infer":  # the baseline: 4 more robots share the model, as they should
                worst = min(worst, ratio)
            loop_cpu, server_cpu = cpu / (rounds * seconds)
            print(f"    {kind:<13} {counts['replies'] / (rounds * (seconds + 0.3)):>14.0f} {counts['closed']:>6} "
                  f"{loop_cpu:>10.2f} {server_cpu:>6.2f} {a:>8.1f} {b:>8.1f} {a_ms:>6.1f} -> {b_ms:<5.1f} "
                  f"{ratio:>6.2f}", flush=True)
        errors.update({t: r.errors for t, r in robots.items()})
        print(f"    robot errors: {errors}; server: {metric(urls['ws'], 'contextflow_throttled_requests_total'):.0f} "
              f"requests throttled, {metric(urls['ws'], 'contextflow_throttled_sessions_total'):.0f} sessions "
              f"throttled, {metric(urls['ws'], 'contextflow_rate_closed_sessions_total'):.0f} closed")
        return worst
    finally:
        for r in robots.values():
            r.close()
        stop_server(proc)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--demos", type=int, default=3000)
    ap.add_argument("--budget-mib", type=int, default=16)
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--only", choices=("cache", "poisoned", "fair"), help="run one section (default: all)")
    ap.add_argument("--fair-seconds", type=float, default=4.0, help="(c): length of each alone and beside phase")
    ap.add_argument("--fair-rounds", type=int, default=3, help="(c): alone/beside rounds per loop")
    ap.add_argument("--loops", default=",".join(LOOPS), help=f"(c)'s loops, comma-separated: {', '.join(LOOPS)}")
    ap.add_argument("--serve-flags", default="", help="(c): extra contextflow-serve flags")
    ap.add_argument("--loop", choices=LOOPS, help=argparse.SUPPRESS)  # (c)'s loop process
    ap.add_argument("--ws", help=argparse.SUPPRESS)
    ap.add_argument("--grpc", help=argparse.SUPPRESS)
    args = ap.parse_args()
    from contextflow.model import build_policy
    from contextflow.server.app import metadata_for
    from contextflow.server.config import ServerConfig
    from contextflow.server.loading import LoadedPolicy

    meta = metadata_for(LoadedPolicy(build_policy(args.preset), "random", "", "fp32"), ServerConfig())
    if args.loop:
        return run_loops(args, meta)
    if args.only in (None, "cache"):
        cache_section(args, meta)
    if args.only in (None, "poisoned"):
        ratio = throughput_section(args, meta)
        print(f"benign throughput beside poisoned / alone = {ratio:.2f} (goal >= 0.8)")
    if args.only in (None, "fair"):
        worst = fair_section(args, meta)
        print(f"robot answers/s beside the worst cheap loop / alone = {worst:.2f} (goal >= 0.8)")


if __name__ == "__main__":
    main()
