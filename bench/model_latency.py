"""Latency of one inference call (one H-action chunk) at the paper's token geometry.

2 cameras, 8 demo frames x 256 patch tokens per camera (224 px, patch 14), 128 demo states and actions, 48 text
tokens, H=50, K=10. On CPU the widths and depths are cut (preset "bench", every width / 4 and depth / 3 of `paper`)
so it runs in a couple of minutes; on a GPU use `--device cuda --preset paper --dtype bf16 --compile`.

(a) ContextFlow, session cache (block-causal: demo KV cached; per call O, S, then K Euler steps of A)
(b) ContextFlow re-encoding the demo every call (vision on all demo frames, compressors, whole prefix: the paper
    code's way)
(c) ContextFlow-Plain (no compressors), session cache
(d) attention="paper" (D+O one block), cached compressed demo tokens, prefix KV per call
Last line: `ratio reencode/cached: X` = (b) / (a).
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

from contextflow.model import ContextFlowPolicy, ExpertConfig, ModelConfig, VisionConfig, build_policy, get_config
from contextflow.model.config import CompressorConfig

PROMPT = "pick up the black bowl on the cookie box and put"  # 47 bytes + BOS = 48 text tokens


def bench_config(preset: str) -> ModelConfig:
    if preset != "bench":
        return get_config(preset)
    return get_config("paper").replace(
        preset="bench", vocab_size=260,
        vision=VisionConfig(image_size=(224, 224), patch=14, width=288, depth=9, mlp=1076, heads=4),
        context=ExpertConfig(512, 6, 1024, heads=8, kv_heads=1, head_dim=64),
        action=ExpertConfig(256, 6, 1024, heads=8, kv_heads=1, head_dim=64),
        image_compressor=CompressorConfig(4, 256), state_compressor=CompressorConfig(2, 256),
        action_compressor=CompressorConfig(2, 256))


def inputs(cfg: ModelConfig, rng: np.random.Generator) -> tuple[dict, dict]:
    h, w = cfg.image_size
    demo = {"images": {c: rng.integers(0, 256, (cfg.demo_frames, h, w, 3), dtype=np.uint8) for c in cfg.cameras},
            "state": rng.normal(size=(cfg.demo_states, cfg.state_dim)).astype(np.float32),
            "actions": rng.normal(size=(cfg.demo_actions, cfg.action_dim)).astype(np.float32), "prompt": PROMPT}
    obs = {"images": {c: rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for c in cfg.cameras},
           "state": rng.normal(size=(cfg.state_dim,)).astype(np.float32), "prompt": PROMPT}
    return demo, obs


def median_ms(fn, device: str, repeats: int, warmup: int) -> float:
    times = []
    for i in range(warmup + repeats):
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        t = time.perf_counter()
        fn()
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        if i >= warmup:
            times.append((time.perf_counter() - t) * 1e3)
    return statistics.median(times)


def make(cfg: ModelConfig, device: str, dtype: torch.dtype, compile_: bool) -> ContextFlowPolicy:
    p = build_policy(cfg, device=device, dtype=dtype)
    if compile_:  # fixed shapes per call kind, so a few static graphs
        p.transformer = torch.compile(p.transformer, dynamic=False)
        p.vision = torch.compile(p.vision, dynamic=False)
    return p


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--preset", default="bench", help="bench (reduced width, CPU) | paper | cpu | tiny")
    ap.add_argument("--dtype", default="fp32", choices=["fp32", "bf16"])
    ap.add_argument("--compile", action="store_true", help="torch.compile the experts and the vision encoder")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=1)
    args = ap.parse_args()
    dtype = torch.bfloat16 if args.dtype == "bf16" else torch.float32
    warmup = max(args.warmup, 3) if args.compile else args.warmup
    cfg = bench_config(args.preset)
    demo, obs = inputs(cfg, np.random.default_rng(0))
    print(f"device {args.device}, preset {cfg.preset}, dtype {args.dtype}, compile {args.compile}, "
          f"threads {torch.get_num_threads()}; H={cfg.action_horizon}, K={cfg.flow_steps}, "
          f"{len(cfg.cameras)} cameras x {cfg.demo_frames} frames x {cfg.vision.num_patches} tokens")

    def run(label: str, policy: ContextFlowPolicy, call) -> float:
        ms = median_ms(call, args.device, args.repeats, warmup)
        print(f"{label:58s} {ms:9.1f} ms  ({cfg.action_horizon / ms * 1e3:8.1f} actions/s)", flush=True)
        return ms

    p = make(cfg, args.device, dtype, args.compile)
    cache = p.encode_demo(demo)
    noise = p.make_noise([0])
    cached = run("(a) ContextFlow, session cache (block-causal)", p, lambda: p.sample_actions([obs], [cache], noise))
    reencode = run("(b) ContextFlow, re-encode demo each call (paper code)", p,
                   lambda: p.sample_actions_uncached([obs], [demo], noise))
    run("    encode_demo alone (once per set_demo)", p, lambda: p.encode_demo(demo))
    del p, cache
    plain = make(cfg.replace(variant="plain"), args.device, dtype, args.compile)
    pc = plain.encode_demo(demo)
    run("(c) ContextFlow-Plain, session cache", plain, lambda: plain.sample_actions([obs], [pc], noise))
    del plain, pc
    paper = make(cfg.replace(attention="paper"), args.device, dtype, args.compile)
    tc = paper.encode_demo(demo)
    run("(d) attention=paper, cached compressed demo tokens", paper, lambda: paper.sample_actions([obs], [tc], noise))
    print(f"ratio reencode/cached: {reencode / cached:.2f}")


if __name__ == "__main__":
    main()
