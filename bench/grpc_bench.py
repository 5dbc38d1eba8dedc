"""gRPC against websockets on one `contextflow-serve` process (both ports open, one model, one batcher, one demo store).

(1) overhead: a LIBERO-size request's round trip minus the server's reported model time (server_timing.infer_ms),
    a websocket and a gRPC ContextFlowClient alternating request by request (A B, B A, ...: drift hits both alike),
    everything pinned to one CPU (as serve_ab.py); median and p90 of each, and the paired difference gRPC - websocket,
    split into the server's side (total_ms - infer_ms) and the rest (client + network: round trip - total_ms).
    Goal (issues 25, 36): the difference within 0.5 ms. Then the gRPC client's stages, timed one by one on the same
    request, so a gap can be read: the validated map -> protobuf Request, its serialization (and the server's
    parse), the stream round trip (client/grpc_transport.py: the caller's thread queues the Request, grpc's thread
    sends it, the caller's thread reads the Reply), the Reply -> map decode.
    --compare-client FILE adds a third side to (1): a gRPC ContextFlowClient on another grpc_transport.py (e.g. an
    earlier commit's, `git show REV:client/grpc_transport.py > /tmp/old_grpc_transport.py`), alternating with the
    other two on the same server, so a change of the client is measured before and after in one run.
(2) throughput: 8 concurrent sessions (threads, each its own sync client and demo): 8 websocket, 8 gRPC, and 4 + 4
    mixed; rounds of the three alternate (order flipped each round), requests/s per configuration and the ratio
    gRPC / websocket.

    python -m bench.grpc_bench [--preset tiny | --ckpt DIR] [--requests 300] [--duration 4] [--rounds 3]
                               [--compare-client FILE]
Random weights of --preset (or a saved checkpoint), one torch thread in the server. Other load on the machine shows
up in every figure; the pairing and the alternation cancel its drift, not its level.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import threading
import time

import numpy as np

from bench.serve_ab import alternate
from bench.serve_bench import QUIET, episode, libero_obs, pct, pin
from contextflow.client import ContextFlowClient, wire
from contextflow.server.launch import start_server_urls, stop_server

SIDES = ("ws", "grpc")
OTHER = "grpc (--compare-client)"


def client_on(path: str) -> type[ContextFlowClient]:
    """A ContextFlowClient whose grpc:// connection is the GrpcConnection of the grpc_transport.py at `path` (loaded as
    a sibling module of contextflow.client, so its relative imports are this checkout's)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("contextflow.client._compared_grpc_transport", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)

    class Compared(ContextFlowClient):
        def _io_connect(self):
            return module.GrpcConnection.connect(self.url, self.api_key, timeout=self.connect_timeout)

    return Compared


def overhead(urls: dict[str, str], obs: dict, requests: int, cpu: set[int], server_pid: int,
             profile: bool, compare: str | None = None) -> dict:
    clients = {side: ContextFlowClient(urls[side]) for side in SIDES}
    if compare:
        clients[OTHER] = client_on(compare)(urls["grpc"])
    for c in clients.values():
        c.set_demo(episode(c.meta, seed=0, steps=40))
    everywhere = os.sched_getaffinity(0)
    pin(server_pid, cpu)  # after connecting: grpc's own threads exist now
    try:
        runs = alternate(clients, obs, requests)
        stages = grpc_stages(clients["grpc"], obs, requests)
        stages["profile"] = profile_grpc_client(clients["grpc"], obs, min(requests, 200)) if profile else ""
    finally:
        pin(server_pid, everywhere)
        for c in clients.values():
            c.close()
    out: dict = {"stages": stages}
    for side in clients:
        out[side] = {
            "rest": [ms - st["infer_ms"] for ms, st in runs[side]],
            "server_side": [st["total_ms"] - st["infer_ms"] for _, st in runs[side]],
            "outside": [ms - st["total_ms"] for ms, st in runs[side]],
            "parse": [st["parse_ms"] for _, st in runs[side]],
            "model": [st["infer_ms"] for _, st in runs[side]],
        }
    for key in ("rest", "server_side", "outside"):
        out[f"diff_{key}"] = [g - w for w, g in zip(out["ws"][key], out["grpc"][key])]
    if compare:
        out["other_vs_ws"] = [g - w for w, g in zip(out["ws"]["rest"], out[OTHER]["rest"])]
        out["grpc_vs_other"] = [g - o for o, g in zip(out[OTHER]["rest"], out["grpc"]["rest"])]
    return out


def grpc_stages(client: ContextFlowClient, obs: dict, requests: int) -> dict[str, float]:
    """The gRPC client's path of one infer, stage by stage (medians, ms), on the live stream of `client`: what
    ContextFlowClient.infer -> GrpcConnection.send/recv do, taken apart."""
    from contextflow.protocol import contextflow_pb2 as pb
    from contextflow.protocol.grpc_wire import reply_message, request_proto

    conn = client._ws  # GrpcConnection: the caller's thread sends and waits on the stream (client/grpc_transport.py)
    t: dict[str, list[float]] = {k: [] for k in ("message", "frame", "to_proto", "serialize", "server_parse",
                                                 "stream", "decode", "whole", "server_total", "model")}
    for i in range(requests):
        t0 = time.perf_counter()
        message = wire.infer_message(obs, client.meta, i)  # validated and resized (both transports do this)
        t1 = time.perf_counter()
        request = request_proto(message)  # the Request, built from the map directly
        t2 = time.perf_counter()
        data = request.SerializeToString()  # what grpc does to it
        t3 = time.perf_counter()
        pb.Request.FromString(data)  # what the server's handler does first (not in server_timing)
        t4 = time.perf_counter()
        conn._stream.write(request)  # onto the stream, from this thread ...
        reply = next(conn._call)  # ... and the reply, on this thread
        t5 = time.perf_counter()
        reply_map = reply_message(reply)  # Reply -> the reply map
        wire.actions_of(reply_map)
        t6 = time.perf_counter()
        wire.packb(message)  # what the websocket client sends instead of to_proto (not part of "whole")
        t7 = time.perf_counter()
        for key, value in (("message", t1 - t0), ("to_proto", t2 - t1), ("serialize", t3 - t2),
                           ("server_parse", t4 - t3), ("stream", t5 - t4), ("decode", t6 - t5),
                           ("whole", t6 - t0 - (t4 - t2)), ("frame", t7 - t6)):
            t[key].append(value * 1e3)
        t["server_total"].append(reply_map["server_timing"]["total_ms"])
        t["model"].append(reply_map["server_timing"]["infer_ms"])
    med = {k: statistics.median(v) for k, v in t.items()}
    med["wire"] = statistics.median(s - st for s, st in zip(t["stream"], t["server_total"]))
    return med


def profile_grpc_client(client: ContextFlowClient, obs: dict, requests: int, top: int = 10) -> str:
    """cProfile of `requests` gRPC infers in the calling thread (grpc's own threads and C-core do not show)."""
    import cProfile
    import io
    import pstats

    prof = cProfile.Profile()
    prof.enable()
    for i in range(requests):
        client.infer(obs, seed=i)
    prof.disable()
    out = io.StringIO()
    out.write(f"    --- calling thread, {requests} infers, by own time\n")
    pstats.Stats(prof, stream=out).sort_stats("tottime").print_stats(top)
    return "\n".join("    " + line for line in out.getvalue().splitlines()
                      if line.strip() and not line.lstrip().startswith(("Ordered by", "List reduced")))


def throughput(clients: list[ContextFlowClient], obs: list[dict], duration: float) -> float:
    """Aggregate requests/s of `clients`, one thread each, for `duration` seconds."""
    counts = [0] * len(clients)
    start = threading.Barrier(len(clients) + 1)
    stop_at = [0.0]

    def robot(i: int) -> None:
        start.wait()
        while time.perf_counter() < stop_at[0]:
            clients[i].infer(obs[i])
            counts[i] += 1

    threads = [threading.Thread(target=robot, args=(i,)) for i in range(len(clients))]
    for th in threads:
        th.start()
    stop_at[0] = time.perf_counter() + duration
    started = time.perf_counter()
    start.wait()
    for th in threads:
        th.join()
    return sum(counts) / (time.perf_counter() - started)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--ckpt", help="a saved checkpoint instead of --preset's random weights")
    ap.add_argument("--requests", type=int, default=300, help="(1): requests per transport, after 20 of warm-up")
    ap.add_argument("--duration", type=float, default=4.0, help="(2): seconds per configuration and round")
    ap.add_argument("--rounds", type=int, default=3, help="(2): rounds of the three configurations")
    ap.add_argument("--sessions", type=int, default=8, help="(2): concurrent sessions")
    ap.add_argument("--cpu", type=int, help="(1): the CPU everything runs on (default: the last one)")
    ap.add_argument("--compare-client", metavar="FILE",
                    help="(1): also a gRPC client on this grpc_transport.py (another commit's), alternating")
    ap.add_argument("--profile", choices=("auto", "yes", "no"), default="auto",
                    help="(1): cProfile the gRPC client's threads (auto: printed when the gap is over 0.5 ms)")
    args = ap.parse_args()

    n = args.sessions
    weights = ["--ckpt", args.ckpt] if args.ckpt else ["--preset", args.preset]
    proc, urls = start_server_urls([*weights, "--torch-threads", "1", "--grpc-port", "0",
                                    "--max-sessions", str(2 * n + 4)], **QUIET)
    try:
        print(f"{args.ckpt or 'preset ' + args.preset}, server torch threads 1; {os.cpu_count()} CPUs; "
              f"load average {os.getloadavg()[0]:.2f}; {urls['ws']} + {urls['grpc']}")
        obs = libero_obs(np.random.default_rng(0))
        cpu = {args.cpu if args.cpu is not None else max(os.sched_getaffinity(0))}
        o = overhead(urls, obs, args.requests, cpu, proc.pid, args.profile != "no", args.compare_client)
        print(f"\n(1) LIBERO-size request, round trip - server model time, {args.requests} per transport, alternating, "
              f"all on CPU {min(cpu)}")
        print("                                   websocket            gRPC       gRPC - ws (paired)")
        print("                                  median   p90     median   p90     median   p90")
        for key, name in (("rest", "round trip - model (infer_ms)"), ("server_side", "  server: total - model"),
                          ("outside", "  client + network: rt - total")):
            w, g, d = o["ws"][key], o["grpc"][key], o[f"diff_{key}"]
            print(f"    {name:30s} {statistics.median(w):6.3f} {pct(w, 90):6.3f}    {statistics.median(g):6.3f} "
                  f"{pct(g, 90):6.3f}    {statistics.median(d):+6.3f} {pct(d, 90):+6.3f}")
        if args.compare_client:
            c, d1, d2 = o[OTHER]["rest"], o["other_vs_ws"], o["grpc_vs_other"]
            print(f"    compared client ({args.compare_client}):\n"
                  f"    {'  round trip - model':30s} {'':13s}    {statistics.median(c):6.3f} {pct(c, 90):6.3f}    "
                  f"{statistics.median(d1):+6.3f} {pct(d1, 90):+6.3f}\n"
                  f"    this client - compared client, paired median {statistics.median(d2):+.3f} ms, p90 "
                  f"{pct(d2, 90):+.3f}")
        print(f"    (server parse_ms: ws {statistics.median(o['ws']['parse']):.3f}, gRPC "
              f"{statistics.median(o['grpc']['parse']):.3f}; model: ws {statistics.median(o['ws']['model']):.3f}, "
              f"gRPC {statistics.median(o['grpc']['model']):.3f} ms)")
        gap = statistics.median(o["diff_rest"])
        s = o["stages"]
        print(f"\n    the gRPC client's stages, taken apart (medians of {args.requests}, ms; "
              "client/grpc_transport.py)")
        for key, name in (("message", "validate + resize (wire.infer_message; ws too)"),
                          ("to_proto", "map -> protobuf Request (ws: msgpack)"),
                          ("frame", "  (the websocket's msgpack frame, for scale)"),
                          ("serialize", "  Request.SerializeToString (in grpc)"),
                          ("server_parse", "  Request.FromString (server's handler)"),
                          ("stream", "send the Request, wait for the Reply"),
                          ("server_total", "  of which server total_ms"),
                          ("wire", "  the rest: grpc, HTTP/2, loopback"),
                          ("decode", "Reply -> map (reply_message)"),
                          ("whole", "all of it, stage by stage")):
            print(f"    {name:44s} {s[key]:7.3f}")
        print(f"    extra work gRPC does that ws does not, at least: to_proto {s['to_proto']:.3f} - msgpack "
              f"{s['frame']:.3f} + server parse {s['server_parse']:.3f} + decode {s['decode']:.3f} = "
              f"{s['to_proto'] - s['frame'] + s['server_parse'] + s['decode']:.3f} ms")

        if s["profile"] and (args.profile == "yes" or abs(gap) > 0.5):
            print(f"\n    cProfile of the gRPC client (gap {gap:+.3f} ms > 0.5 ms)\n{s['profile']}")
        print(f"\n(2) throughput, {n} concurrent sessions (threads, each its own sync client and demo), "
              f"{args.rounds} rounds x {args.duration:g} s, order flipped each round")
        configs = {f"{n} websocket": ["ws"] * n, f"{n // 2} + {n - n // 2} mixed": ["ws", "grpc"] * (n // 2) +
                   ["ws"] * (n % 2), f"{n} gRPC": ["grpc"] * n}
        pool = {side: [ContextFlowClient(urls[side], timeout=60) for _ in range(n)] for side in SIDES}
        for side in SIDES:
            for i, c in enumerate(pool[side]):
                c.set_demo(episode(c.meta, seed=100 + i, steps=40))
        observations = [libero_obs(np.random.default_rng(i)) for i in range(n)]
        members = {name: [pool[side][i] for i, side in enumerate(sides)] for name, sides in configs.items()}
        for name in configs:  # warm-up
            throughput(members[name], observations, 1.0)
        rps: dict[str, list[float]] = {name: [] for name in configs}
        for r in range(args.rounds):
            for name in list(configs) if r % 2 == 0 else list(configs)[::-1]:
                rps[name].append(throughput(members[name], observations, args.duration))
        for side in SIDES:
            for c in pool[side]:
                c.close()
        print("    configuration        req/s (median of rounds)   rounds")
        for name in configs:
            print(f"    {name:20s} {statistics.median(rps[name]):10.1f}              "
                  + " ".join(f"{v:.1f}" for v in rps[name]))
        w, g = statistics.median(rps[f"{n} websocket"]), statistics.median(rps[f"{n} gRPC"])
        paired = statistics.median(gr / wr for wr, gr in zip(rps[f"{n} websocket"], rps[f"{n} gRPC"]))
        print(f"    throughput at {n} sessions, gRPC / websocket: {g / w:.2f}x (per round, median {paired:.2f}x); "
              f"mixed / websocket {statistics.median(rps[list(configs)[1]]) / w:.2f}x")

        print(f"\ngRPC - websocket, round trip minus model time, paired median: {gap:+.3f} ms "
              f"(goal within 0.5 ms: {'met' if abs(gap) <= 0.5 else 'NOT met'})")
    finally:
        stop_server(proc)


if __name__ == "__main__":
    main()
