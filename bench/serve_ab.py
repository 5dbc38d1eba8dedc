"""A/B of two contextflow-serve processes side by side: the same client, requests alternating between them, so the
machine's drift hits both alike. Prints, per server, the median round trip minus the server's own model time (what
the path around the model costs) and the paired difference B - A.

    python -m bench.serve_ab --b-args "--event-loop uvloop" --a-args "--event-loop asyncio"
    python -m bench.serve_ab --a-pythonpath /tmp/old   # A: another checkout (a folder holding `contextflow/`)

Both run random weights of --preset (the same seed), one torch thread, pinned with this process to one CPU (as
serve_bench's section (a): docs/SERVING.md).
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np

from bench.serve_bench import QUIET, episode, libero_obs, pin
from contextflow.client import ContextFlowClient
from contextflow.server.launch import start_server, stop_server


def alternate(clients: dict[str, ContextFlowClient], obs: dict, requests: int, warmup: int = 20,
              ) -> dict[str, list[tuple[float, dict]]]:
    """`requests` infers on each client (after `warmup`), alternating between them, the order flipped every round
    (A B, B A, ...) so the machine's drift hits every side alike. Per side, each request's round trip in ms and its
    server_timing, in order: the i-th entries of two sides are a pair."""
    runs: dict[str, list[tuple[float, dict]]] = {side: [] for side in clients}
    sides = list(clients)
    for i in range(requests + warmup):
        for side in sides if i % 2 else sides[::-1]:
            t = time.perf_counter()
            clients[side].infer(obs, seed=i)
            ms = (time.perf_counter() - t) * 1e3
            if i >= warmup:
                runs[side].append((ms, dict(clients[side].server_timing)))
    return runs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--requests", type=int, default=300, help="requests to each server (after 20 of warm-up)")
    for side in ("a", "b"):
        ap.add_argument(f"--{side}-args", default="", help=f"extra contextflow-serve flags for server {side.upper()}")
        ap.add_argument(f"--{side}-pythonpath", default="",
                        help=f"PYTHONPATH for server {side.upper()} (another checkout's code; unset: this one)")
    ap.add_argument("--cpu", type=int, help="the CPU everything runs on (default: the last one)")
    args = ap.parse_args()

    servers = {}
    for side in ("a", "b"):
        env = {"PYTHONPATH": getattr(args, f"{side}_pythonpath")} if getattr(args, f"{side}_pythonpath") else {}
        servers[side] = start_server(["--preset", args.preset, "--torch-threads", "1",
                                      *getattr(args, f"{side}_args").split()], env=env, **QUIET)
    try:
        obs = libero_obs(np.random.default_rng(0))
        clients = {side: ContextFlowClient(url) for side, (_, url) in servers.items()}
        for c in clients.values():
            c.set_demo(episode(c.meta, seed=0, steps=40))
        cpu = {args.cpu if args.cpu is not None else max(os.sched_getaffinity(0))}
        for proc, _ in servers.values():
            pin(proc.pid, cpu)
        rest = {side: [ms - timing["infer_ms"] for ms, timing in runs]
                for side, runs in alternate(clients, obs, args.requests).items()}
        for c in clients.values():
            c.close()
    finally:
        for proc, _ in servers.values():
            stop_server(proc)
    for side in ("a", "b"):
        print(f"{side.upper()} ({getattr(args, f'{side}_args') or 'defaults'}"
              f"{', PYTHONPATH ' + getattr(args, f'{side}_pythonpath') if getattr(args, f'{side}_pythonpath') else ''}):"
              f" round trip - server model time {statistics.median(rest[side]):.3f} ms")
    paired = [b - a for a, b in zip(rest["a"], rest["b"])]
    print(f"B - A, paired median of {len(paired)}: {statistics.median(paired):+.3f} ms")


if __name__ == "__main__":
    main()
