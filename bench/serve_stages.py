"""The request path's stages in one process, hot (back to back) and after a wait (docs/SERVING.md, "after a wait").

On this VM code that runs after ~15 ms of something else costs several times what it costs back to back, and every
stage of a served request runs after such a wait. This times each stage both ways, alternating, on one CPU:
    python -m bench.serve_stages [--wait sleep|busy] [--cpu N] [--n 300]
`sleep`: 15 ms asleep (as a process waiting on a socket); `busy`: 15 ms of 256x256 matmuls (as a model call on the
same CPU). Stages: the client's frame (validate + resize 2 x 224x224 + msgpack), its parse alone, one resize, the
server's unpackb, unpackb + parse_request, the client's reply decode.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np

from bench.serve_bench import libero_obs, reply_frame


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--wait", choices=("sleep", "busy"), default="busy")
    ap.add_argument("--cpu", type=int, help="pin to this CPU (default: the last one)")
    ap.add_argument("--n", type=int, default=300, help="timings per stage (half hot, half after a wait)")
    ap.add_argument("--preset", default="tiny")
    args = ap.parse_args()
    os.sched_setaffinity(0, {args.cpu if args.cpu is not None else max(os.sched_getaffinity(0))})

    import torch

    from contextflow.client import wire
    from contextflow.model import build_policy
    from contextflow.protocol import parse_observation, parse_request, resize_with_pad, unpackb
    from contextflow.server.app import metadata_for
    from contextflow.server.config import ServerConfig
    from contextflow.server.loading import LoadedPolicy

    torch.set_num_threads(1)
    meta = metadata_for(LoadedPolicy(build_policy(args.preset, device="cpu"), "random", "preset", "fp32"),
                        ServerConfig())
    obs = libero_obs(np.random.default_rng(0))
    image = next(v for k, v in obs.items() if isinstance(v, np.ndarray) and v.ndim == 3)
    frame = wire.infer_frame(obs, meta, 0)
    reply = reply_frame(meta)
    stages = {
        "client: infer_frame": lambda: wire.infer_frame(obs, meta, 1),
        "client: parse_observation": lambda: parse_observation(obs, meta),
        "client: resize one image": lambda: resize_with_pad(image, *meta.image_size),
        "server: unpackb": lambda: unpackb(frame),
        "server: unpackb + parse_request": lambda: parse_request(unpackb(frame), meta),
        "client: decode the reply": lambda: wire.actions_of(wire.decode_reply(reply)),
    }
    work = np.random.default_rng(1).random((256, 256))

    def wait() -> None:
        if args.wait == "sleep":
            time.sleep(0.015)
            return
        until, x = time.perf_counter() + 0.015, work
        while time.perf_counter() < until:
            x = x @ work.T * 1e-3

    print(f"stage timings, median of {args.n // 2} each (µs); after a wait: {args.wait} 15 ms")
    print(f"    {'stage':34s} {'hot':>8s} {'after a wait':>13s}")
    for name, stage in stages.items():
        hot, cold = [], []
        for i in range(args.n):
            if i % 2:
                wait()
            t = time.perf_counter()
            stage()
            (cold if i % 2 else hot).append((time.perf_counter() - t) * 1e6)
        print(f"    {name:34s} {statistics.median(hot):8.1f} {statistics.median(cold):13.1f}")


if __name__ == "__main__":
    main()
