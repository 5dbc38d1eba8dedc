"""Throughput with 1, 2 and 3 `contextflow-serve` replicas behind HAProxy (the shipped deploy/haproxy.cfg, only
its addresses changed: deploy/local_haproxy.py), in one run: the same concurrent sessions, each with its own demo,
through the balancer to the first 1, 2, 3 replicas in turn; beside them one replica reached directly (what the
balancer costs). Prints req/s, latency and the ratio to one replica; the last line holds the 2 / 1 and 3 / 1 ratios.

    python -m bench.replicas_bench [--sessions 12] [--duration 5] [--preset tiny] [--rounds 1]

Every replica is a real process on 127.0.0.1 with one torch thread. On this project's 2-core machine the replicas,
HAProxy and the benchmark's clients share 2 cores, so the ratios here say how little a box without spare cores
gains, not what replicas on their own GPUs gain (there each replica brings its own GPU: throughput adds up until
the balancer or the network is the limit).
"""

from __future__ import annotations

import argparse
import asyncio
import os

from bench.serve_bench import QUIET, bench_sessions
from contextflow.client import ContextFlowClient
from contextflow.server.launch import start_server, stop_server
from deploy.local_haproxy import Balancer

REPLICAS = (1, 2, 3)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--sessions", type=int, default=12, help="concurrent sessions (robots), each its own demo")
    ap.add_argument("--duration", type=float, default=5.0, help="seconds per setting (after 1 s of warm-up)")
    ap.add_argument("--rounds", type=int, default=1, help="repeat the 1/2/3 sweep (the box drifts: compare rounds)")
    args = ap.parse_args()

    servers = [start_server(["--preset", args.preset, "--torch-threads", "1", "--max-sessions", str(args.sessions + 4)],
                            **QUIET) for _ in range(max(REPLICAS))]
    ports = [int(url.rsplit(":", 1)[1]) for _, url in servers]
    try:
        with ContextFlowClient(servers[0][1]) as probe:
            meta = probe.meta
        print(f"preset {args.preset}, {args.sessions} sessions, {args.duration:g} s per setting; "
              f"{os.cpu_count()} CPUs shared by every replica, HAProxy and the clients; "
              f"load average {os.getloadavg()[0]:.2f}")
        print("    setting                     req/s   ratio   mean batch   p50 ms   p99 ms")
        ratios: dict[int, list[float]] = {n: [] for n in REPLICAS}
        for _ in range(args.rounds):
            direct = asyncio.run(bench_sessions(servers[0][1], meta, args.sessions, args.duration))
            row("1 replica, direct", direct, None)
            base = None
            for n in REPLICAS:
                with Balancer(ports[:n]) as lb:
                    r = asyncio.run(bench_sessions(lb.url, meta, args.sessions, args.duration))
                base = base or r["rps"]
                ratios[n].append(r["rps"] / base)
                row(f"{n} replica{'s' if n > 1 else ' '} behind HAProxy", r, base)
            print(f"    HAProxy's cost at 1 replica: {100 * (1 - base / direct['rps']):.1f}% of direct req/s")
        print(f"\n{os.cpu_count()} CPU cores cap this: the replicas share them (and split the sessions, so each "
              "batches fewer),\nso more replicas cannot add throughput here; on their own GPUs each brings its "
              "own compute")
        print(f"throughput behind HAProxy, 2 replicas / 1: {fmt(ratios[2])}, 3 replicas / 1: {fmt(ratios[3])}")
    finally:
        for proc, _ in servers:
            stop_server(proc)


def row(name: str, r: dict[str, float], base: float | None) -> None:
    ratio = f"{r['rps'] / base:6.2f}x" if base else "      -"
    print(f"    {name:26s} {r['rps']:7.1f} {ratio} {r['mean_batch']:11.2f} {r['p50']:8.1f} {r['p99']:8.1f}")


def fmt(values: list[float]) -> str:
    return " / ".join(f"{v:.2f}x" for v in values)


if __name__ == "__main__":
    main()
