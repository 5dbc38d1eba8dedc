"""Serving benchmark: what the network path costs, and what cross-session batching buys.

(a) overhead: loopback round trip of a LIBERO-size request (2 x 224x224x3 uint8 + 8-d state + prompt) minus the
    in-process time of the same call (observation preparation + sample_actions on the same weights), beside the
    transport floor (the same frame echoed by a server that does nothing but hold the CPU as long, read with
    websockets' own sync client); goal: overhead <= floor + 0.5 ms. Also printed: the same echo read with
    ContextFlow's transport (client/transport.py), and the server's model time minus the in-process one (two copies
    of the same weights in two processes: their speeds differ by a few tenths of a ms, which moves the overhead).
(b) throughput: aggregate requests/s with 1, 4, 8, 16 concurrent sessions (each its own demo), ratio to 1;
    goal >= 1.5x at 8 sessions on CPU (>= 3x on a GPU).
(c) latency: p50 / p99 per concurrency level.
(d) breakdown of one request: client encode, network, server parse / queue / model / reply, client decode.

    python -m bench.serve_bench [--preset tiny] [--duration 5] [--device cpu]
The server is a real `contextflow-serve` process on 127.0.0.1 (random weights of --preset; the in-process
reference builds the same weights). Other load on the machine shows up in every figure: read them side by side.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import statistics
import struct
import subprocess
import sys
import time
from collections import defaultdict

import numpy as np

from contextflow.client import AsyncContextFlowClient, ContextFlowClient
from contextflow.protocol import Episode, Metadata, packb, parse_episode, parse_observation
from contextflow.server.launch import start_server, stop_server

# start_server's options for the benchmarks' servers: warnings and up, shown only if one fails to start
QUIET = {"echo": False, "log_level": "WARNING"}


ECHO_SERVER = """
import asyncio, struct, sys, time
from websockets.asyncio.server import serve
reply = bytes(int(sys.argv[1]))
async def echo(ws):
    async for frame in ws:
        until = time.perf_counter() + struct.unpack_from("<d", frame)[0]
        while time.perf_counter() < until:  # hold the CPU as a model call would (the client waits meanwhile)
            pass
        await ws.send(reply)
async def main():
    async with serve(echo, "127.0.0.1", 0, compression=None, max_size=None) as s:
        print(s.sockets[0].getsockname()[1], flush=True)
        await asyncio.Future()
asyncio.run(main())
"""


class EchoServer:
    """A websockets server that does nothing but answer `reply_bytes` after holding the CPU for as long as the frame
    asks: the transport floor, i.e. what moving the bytes costs when both ends wait as around a real model call.
    Read with websockets' own sync client (`ours=False`, the floor) or ContextFlow's transport (`ours=True`); one
    process per client, so each echo wakes a server that has been idle as long as the real one."""

    def __init__(self, reply_bytes: int, ours: bool = False) -> None:
        from websockets.sync.client import connect

        from contextflow.client.transport import Connection

        self.proc = subprocess.Popen([sys.executable, "-c", ECHO_SERVER, str(reply_bytes)], stdout=subprocess.PIPE,
                                     text=True)
        url = f"ws://127.0.0.1:{int(self.proc.stdout.readline())}"
        self.ws = Connection.connect(url) if ours else connect(url, compression=None, max_size=None, legacy=True)

    def round_trip(self, frame_bytes: int, hold_s: float) -> float:
        """Seconds for one echo of a frame_bytes frame whose answer waits hold_s (not included)."""
        payload = struct.pack("<d", hold_s) + bytes(max(0, frame_bytes - 8))
        t = time.perf_counter()
        self.ws.send(payload)
        self.ws.recv()
        return time.perf_counter() - t - hold_s

    def close(self) -> None:
        self.ws.close()
        self.proc.terminate()
        self.proc.wait(10)


def pin(server_pid: int, cpus: set[int]) -> None:
    """Every thread of this process and of the server to these CPUs (affinity is per thread on Linux)."""
    for pid in (os.getpid(), server_pid):
        for tid in os.listdir(f"/proc/{pid}/task"):
            try:
                os.sched_setaffinity(int(tid), cpus)
            except ProcessLookupError:  # a thread that ended since the listing (e.g. a finished to_thread call)
                pass


def libero_obs(rng: np.random.Generator) -> dict:
    return {
        "observation/image": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
        "observation/wrist_image": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
        "observation/state": rng.normal(size=8).astype(np.float32),
        "prompt": "pick up the black bowl next to the plate and place it on the plate",
    }


def episode(meta: Metadata, seed: int, steps: int = 200) -> Episode:
    rng = np.random.default_rng(seed)
    return Episode(
        images={c: rng.integers(0, 256, (steps, 224, 224, 3), dtype=np.uint8) for c in meta.cameras},
        state=rng.normal(size=(steps, meta.state_dim)).astype(np.float32),
        actions=rng.normal(size=(steps, meta.action_dim)).astype(np.float32),
        prompt=f"task {seed}",
    )


def reply_frame(meta: Metadata) -> bytes:
    """A reply of the server's shape (an action chunk and its server_timing), for echoes and decode timings."""
    return packb({"actions": np.zeros((meta.action_horizon, meta.action_dim), np.float32),
                  "server_timing": {k: 0.0 for k in ("infer_ms", "queue_ms", "batch_size", "parse_ms", "total_ms")}})


def pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q))


def bench_overhead(url: str, policy, meta: Metadata, n: int) -> dict[str, float]:
    """Two interleaved loops, so background load hits each pair alike. First, the robot's path, with one session
    (the ContextFlowClient) on the server: an in-process call, a client round trip (it resizes to the model's image
    size before sending), the same round trip done step by step to split it up, and the transport floor (an echo of
    the client's frame that answers after holding the CPU as long as that iteration's in-process model call).
    Then openpi's path: an in-process call and a raw frame (224x224 images, the server resizes)."""
    from websockets.sync.client import connect

    from contextflow.client import wire

    rng = np.random.default_rng(0)
    ep = episode(meta, seed=0)
    demo = parse_episode(ep.to_wire(), meta)
    cache = policy.encode_demo(demo.to_wire())
    obs = libero_obs(rng)

    def local(i: int) -> tuple[float, float]:
        t0 = time.perf_counter()
        o = parse_observation(obs, meta).to_model(demo.prompt)
        t1 = time.perf_counter()
        policy.sample_actions([o], [cache], noise=policy.make_noise([i]))
        return t1 - t0, time.perf_counter() - t1

    frame_bytes = len(wire.infer_frame(obs, meta, 0))
    reply_bytes = len(reply_frame(meta))
    t: dict[str, list[float]] = defaultdict(list)
    echo, echo_ours = EchoServer(reply_bytes), EchoServer(reply_bytes, ours=True)
    with ContextFlowClient(url) as client:
        client.set_demo(ep)
        for i in range(n + 10):
            prepare, model = local(i)
            t2 = time.perf_counter()
            client.infer(obs, seed=i)
            t3 = time.perf_counter()
            floor = echo.round_trip(frame_bytes, model)
            floor_ours = echo_ours.round_trip(frame_bytes, model)
            # The same request step by step, as client.infer does it: encode, send, receive, decode.
            t4 = time.perf_counter()
            frame = wire.infer_frame(obs, meta, i)
            t5 = time.perf_counter()
            client._ws.send(frame)
            reply = client._ws.recv()
            t6 = time.perf_counter()
            wire.actions_of(parsed := wire.decode_reply(reply))
            t7 = time.perf_counter()
            if i < 10:  # warm-up
                continue
            st = parsed["server_timing"]
            for key, value in (("local", prepare + model), ("prepare", prepare), ("model", model),
                               ("client", t3 - t2), ("floor", floor), ("floor_ours", floor_ours), ("encode", t5 - t4),
                               ("wire", t6 - t5 - st["total_ms"] / 1e3), ("decode", t7 - t6)):
                t[key].append(value * 1e3)
            t["server_model"].append(st["infer_ms"])
            t["parse"].append(st["parse_ms"])
            t["queue"].append(st["queue_ms"])
            t["server_rest"].append(st["total_ms"] - st["parse_ms"] - st["queue_ms"] - st["infer_ms"])
            t["client_overhead"].append(t["client"][-1] - t["local"][-1])
            t["client_minus_server_model"].append((t3 - t2) * 1e3 - client.server_timing["infer_ms"])
            t["server_minus_local_model"].append(client.server_timing["infer_ms"] - model * 1e3)
    echo.close()
    echo_ours.close()
    with connect(url, compression=None, max_size=None, legacy=True) as raw:
        raw.recv()  # metadata
        raw.send(packb({"op": "set_demo", "demo": demo.to_wire()}))
        raw.recv()
        for i in range(n + 10):
            prepare, model = local(i)
            t8 = time.perf_counter()
            raw.send(packb({**obs, "seed": i}))
            wire.actions_of(wire.decode_reply(raw.recv()))
            if i >= 10:
                t["raw"].append((time.perf_counter() - t8) * 1e3)
                t["raw_overhead"].append(t["raw"][-1] - (prepare + model) * 1e3)
    return {k: statistics.median(v) for k, v in t.items()}


async def bench_sessions(url: str, meta: Metadata, sessions: int, duration: float) -> dict[str, float]:
    clients = [AsyncContextFlowClient(url, timeout=60) for _ in range(sessions)]
    for i, c in enumerate(clients):
        await c.open()
        await c.set_demo(episode(meta, seed=100 + i, steps=40))
    obs = [libero_obs(np.random.default_rng(i)) for i in range(sessions)]
    latencies: list[float] = []
    batch_sizes: list[int] = []
    stop_at = 0.0

    async def robot(i: int) -> int:
        done = 0
        while time.perf_counter() < stop_at:
            t = time.perf_counter()
            await clients[i].infer(obs[i])
            latencies.append((time.perf_counter() - t) * 1e3)
            batch_sizes.append(clients[i].server_timing["batch_size"])
            done += 1
        return done

    stop_at = time.perf_counter() + 1.0  # warm-up round
    await asyncio.gather(*(robot(i) for i in range(sessions)))
    latencies.clear()
    batch_sizes.clear()
    started = time.perf_counter()
    stop_at = started + duration
    counts = await asyncio.gather(*(robot(i) for i in range(sessions)))
    elapsed = time.perf_counter() - started
    for c in clients:
        await c.close()
    return {"rps": sum(counts) / elapsed, "p50": pct(latencies, 50), "p99": pct(latencies, 99),
            "mean_batch": float(np.mean(batch_sizes))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--duration", type=float, default=5.0, help="seconds per concurrency level")
    ap.add_argument("--requests", type=int, default=200, help="round trips for the overhead figure")
    ap.add_argument("--sessions", default="1,4,8,16")
    ap.add_argument("--torch-threads", type=int, default=1,
                    help="intra-op threads of server and in-process reference alike (1: the client shares the CPUs)")
    ap.add_argument("--cpu", type=int, help="the CPU that (a) runs on, server and all (default: the last one)")
    ap.add_argument("--server-args", default="", help="extra contextflow-serve flags, e.g. '--batch-window-ms 5'")
    args = ap.parse_args()

    import torch

    from contextflow.model import build_policy
    from contextflow.server.app import metadata_for
    from contextflow.server.loading import LoadedPolicy
    from contextflow.server.config import ServerConfig

    torch.set_num_threads(args.torch_threads)

    policy = build_policy(args.preset, device=args.device)  # the same seed-0 weights the server builds
    meta = metadata_for(LoadedPolicy(policy, "random", "preset (benchmark)", "fp32"), ServerConfig())
    levels = [int(s) for s in args.sessions.split(",")]
    proc, url = start_server(["--preset", args.preset, "--device", args.device,
                              "--max-sessions", str(max(levels) + 4), "--torch-threads", str(args.torch_threads),
                              *args.server_args.split()], **QUIET)
    try:
        print(f"preset {args.preset} on {args.device}; {os.cpu_count()} CPUs; torch threads per process: "
              f"{torch.get_num_threads()}; load average {os.getloadavg()[0]:.2f}")
        # (a) runs with this process, the server and the echo server on one CPU: the figures subtract one
        # process's model time from another's, and on a shared box two cores can differ by more than the overhead.
        everywhere = os.sched_getaffinity(0)
        one = {args.cpu if args.cpu is not None else max(everywhere)}
        pin(proc.pid, one)
        o = bench_overhead(url, policy, meta, args.requests)
        pin(proc.pid, everywhere)
        print("\n(a) LIBERO-size request (2 x 224x224x3 uint8 + 8-d state + prompt), median of "
              f"{args.requests}, model image size {meta.image_size[0]}x{meta.image_size[1]}, all on CPU {min(one)}")
        print(f"    in-process (prepare + model)               {o['local']:8.3f} ms   "
              f"(prepare {o['prepare']:.3f}, model {o['model']:.3f} ms)")
        print(f"    server-reported model time                 {o['server_model']:8.3f} ms")
        print(f"    ContextFlowClient round trip               {o['client']:8.3f} ms   (resizes before sending)")
        print(f"    client - server model time (paired)        {o['client_minus_server_model']:8.3f} ms")
        print(f"    server model - in-process model (paired)   {o['server_minus_local_model']:8.3f} ms   "
              "(the same weights, two processes)")
        print(f"    raw openpi-style frame round trip          {o['raw']:8.3f} ms   (224x224 on the wire)")
        print(f"    raw frame - in-process                     {o['raw_overhead']:8.3f} ms")
        floor = o["floor"]
        print(f"    transport floor                            {floor:8.3f} ms   (the client's frame echoed after "
              "holding the CPU as long as the model; websockets' sync client)")
        print(f"    the same echo, ContextFlow's transport     {o['floor_ours']:8.3f} ms   (the reply read by the waiting "
              "thread: client/transport.py)")
        met = o["client_overhead"] <= floor + 0.5
        print(f"    ContextFlowClient round trip - in-process  {o['client_overhead']:8.3f} ms   "
              f"(goal <= floor + 0.5 = {floor + 0.5:.3f} ms: {'met' if met else 'NOT met'})")

        print("\n(d) where a ContextFlowClient request's time goes (medians; docs/SERVING.md)")
        for name, value in (("client: validate, resize, encode", o["encode"]),
                            ("network + websockets, both ways", o["wire"]),
                            ("server: decode + validate (parse_ms)", o["parse"]),
                            ("server: queue -> model call (queue_ms)", o["queue"]),
                            ("server: model (infer_ms)", o["server_model"]),
                            ("server: back from the model, reply", o["server_rest"]),
                            ("client: decode the reply", o["decode"])):
            print(f"    {name:40s} {value:8.3f} ms")

        print("\n(b, c) concurrent sessions, each with its own demo, "
              f"{args.duration:g} s each\n    sessions   req/s   ratio   mean batch   p50 ms   p99 ms")
        results = {}
        for n in levels:
            r = asyncio.run(bench_sessions(url, meta, n, args.duration))
            results[n] = r
            base = results[levels[0]]["rps"]
            print(f"    {n:8d} {r['rps']:7.1f} {r['rps'] / base:6.2f}x {r['mean_batch']:11.2f} "
                  f"{r['p50']:8.1f} {r['p99']:8.1f}")
        if 8 in results and 1 in results:
            print(f"\nthroughput at 8 sessions / 1 session: {results[8]['rps'] / results[1]['rps']:.2f}x "
                  "(goal >= 1.5x on CPU, >= 3x on a GPU)")
    finally:
        stop_server(proc)


if __name__ == "__main__":
    main()
