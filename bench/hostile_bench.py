"""Hostile load against a real `contextflow-serve` (issue 24): what a cached demo really costs against what the
cache counts, and benign throughput with and without poisoned neighbours. Prints ratios; the last line matters.

    python bench/hostile_bench.py [--preset tiny] [--demos 3000] [--budget-mib 16] [--seconds 3]

(a) distinct demos (one subsampled demo under N prompts) into a server with a large budget (nothing evicted):
    RSS per demo against the counted bytes per demo; then into a server with --budget-mib: RSS growth against
    the budget after about 3x the budget's worth of demos.
(b) four benign sessions inferring as fast as they can, alone and beside four poisoned ones (a demo of 3e38
    states, then an infer every 10 ms), alternating phases of --seconds: benign answers per second, and the ratio.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from pathlib import Path

import numpy as np
from websockets.sync.client import connect

sys.path.insert(0, str(Path(__file__).resolve().parent))
from serve_bench import start_server  # noqa: E402

from contextflow.client import ContextFlowClient  # noqa: E402
from contextflow.protocol import Episode, Metadata, make_set_demo, packb, parse_episode, unpackb  # noqa: E402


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
    proc, url = start_server(["--preset", args.preset, "--torch-threads", "1", "--cache-bytes", str(2**40)])
    try:
        n = args.demos // 3
        grown, counted = fill(url, proc.pid, meta, n)
        counted_per = counted / (n + 20)
        print(f"(a) no eviction, {n} demos: RSS {grown / n / 1024:.1f} KiB per demo, counted "
              f"{counted_per / 1024:.1f} KiB: real / counted = {grown / n / counted_per:.2f}")
    finally:
        proc.terminate()
        proc.wait()
    budget = args.budget_mib * 2**20
    proc, url = start_server(["--preset", args.preset, "--torch-threads", "1", "--cache-bytes", str(budget)])
    try:
        grown, counted = fill(url, proc.pid, meta, args.demos)
        print(f"(a) budget {args.budget_mib} MiB, {args.demos} demos ({metric(url, 'contextflow_demo_cache_evictions_total'):.0f}"
              f" evicted): RSS grew {grown / 2**20:.1f} MiB, counted {counted / 2**20:.1f} MiB, pool "
              f"{metric(url, 'contextflow_demo_cache_pool_bytes') / 2**20:.1f} MiB: RSS growth / budget = "
              f"{grown / budget:.2f}")
    finally:
        proc.terminate()
        proc.wait()


def throughput_section(args: argparse.Namespace, meta: Metadata) -> float:
    proc, url = start_server(["--preset", args.preset, "--torch-threads", "1"])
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
        proc.terminate()
        proc.wait()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--demos", type=int, default=3000)
    ap.add_argument("--budget-mib", type=int, default=16)
    ap.add_argument("--seconds", type=float, default=3.0)
    args = ap.parse_args()
    from contextflow.model import build_policy
    from contextflow.server.app import metadata_for
    from contextflow.server.config import ServerConfig
    from contextflow.server.loading import LoadedPolicy

    meta = metadata_for(LoadedPolicy(build_policy(args.preset), "random", "", "fp32"), ServerConfig())
    cache_section(args, meta)
    ratio = throughput_section(args, meta)
    print(f"benign throughput beside poisoned / alone = {ratio:.2f} (goal >= 0.8)")


if __name__ == "__main__":
    main()
