"""Latency of one inference call (one H-action chunk) at the paper's token geometry.

2 cameras, 8 demo frames x 256 patch tokens per camera (224 px, patch 14), 128 demo states and actions, 48 text
tokens, H=50, K=10. On CPU the widths and depths are cut (preset "bench", every width / 4 and depth / 3 of `paper`)
so it runs in a couple of minutes; on a GPU use `--device cuda --preset paper --dtype bf16 --compile`.

(a) ContextFlow, session cache (block-causal: demo KV cached; per call O, S, then K Euler steps of A)
(b) ContextFlow re-encoding the demo every call (vision on all demo frames, compressors, whole prefix: the paper
    code's way)
(c) ContextFlow-Plain (no compressors), session cache
(d) attention="demo_obs_joint" (D+O one block), cached compressed demo tokens, prefix KV per call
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


def median_ms(calls: dict[str, callable], device: str, repeats: int, warmup: int) -> dict[str, float]:
    """Median wall time per call; the calls take turns so that load from other processes hits all alike."""
    times: dict[str, list[float]] = {k: [] for k in calls}
    for i in range(warmup + repeats):
        for name, fn in calls.items():
            if device.startswith("cuda"):
                torch.cuda.synchronize()
            t = time.perf_counter()
            fn()
            if device.startswith("cuda"):
                torch.cuda.synchronize()
            if i >= warmup:
                times[name].append((time.perf_counter() - t) * 1e3)
    return {k: statistics.median(v) for k, v in times.items()}


def make(cfg: ModelConfig, device: str, dtype: torch.dtype, compile_mode: str | None) -> ContextFlowPolicy:
    p = build_policy(cfg, device=device, dtype=dtype)
    if compile_mode:  # fixed shapes per call kind, so a few static graphs ("reduce-overhead" adds CUDA graphs)
        # one graph per call kind (demo, O, S, A step, D+O) and policy: more than dynamo's default of 8
        for knob in ("recompile_limit", "cache_size_limit"):
            if hasattr(torch._dynamo.config, knob):
                setattr(torch._dynamo.config, knob, 64)
        p.transformer = torch.compile(p.transformer, dynamic=False, mode=compile_mode)
        p.vision = torch.compile(p.vision, dynamic=False, mode=compile_mode)
    return p


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--preset", default="bench", help="bench (reduced width, CPU) | paper | cpu | tiny")
    ap.add_argument("--dtype", default="fp32", choices=["fp32", "bf16"])
    ap.add_argument("--compile", action="store_true", help="torch.compile the experts and the vision encoder")
    ap.add_argument("--compile-mode", default="default", help="torch.compile mode: default | reduce-overhead "
                    "(CUDA graphs) | max-autotune")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads (1 is steadier on a busy box)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    dtype = torch.bfloat16 if args.dtype == "bf16" else torch.float32
    warmup = max(args.warmup, 3) if args.compile else args.warmup
    mode = args.compile_mode if args.compile else None
    cfg = bench_config(args.preset)
    demo, obs = inputs(cfg, np.random.default_rng(0))
    print(f"device {args.device}, preset {cfg.preset}, dtype {args.dtype}, compile {args.compile}, "
          f"threads {torch.get_num_threads()}; H={cfg.action_horizon}, K={cfg.flow_steps}, "
          f"{len(cfg.cameras)} cameras x {cfg.demo_frames} frames x {cfg.vision.num_patches} tokens")

    p = make(cfg, args.device, dtype, mode)
    plain = make(cfg.replace(variant="plain"), args.device, dtype, mode)
    paper = make(cfg.replace(attention="demo_obs_joint"), args.device, dtype, mode)
    cache, plain_cache, paper_cache = p.encode_demo(demo), plain.encode_demo(demo), paper.encode_demo(demo)
    noise = p.make_noise([0])
    calls = {
        "(a) ContextFlow, session cache (block-causal)": lambda: p.sample_actions([obs], [cache], noise),
        "(b) ContextFlow, re-encode demo each call (paper code)": lambda: p.sample_actions_uncached([obs], [demo],
                                                                                                    noise),
        "(c) ContextFlow-Plain, session cache": lambda: plain.sample_actions([obs], [plain_cache], noise),
        "(d) attention=demo_obs_joint, cached compressed demo tokens": lambda: paper.sample_actions([obs], [paper_cache],
                                                                                         noise),
        "    encode_demo alone (once per set_demo)": lambda: p.encode_demo(demo),
    }
    ms = median_ms(calls, args.device, args.repeats, warmup)
    for label, t in ms.items():
        print(f"{label:58s} {t:9.1f} ms  ({cfg.action_horizon / t * 1e3:8.1f} actions/s)", flush=True)
    cached, reencode = ms["(a) ContextFlow, session cache (block-causal)"], \
        ms["(b) ContextFlow, re-encode demo each call (paper code)"]
    print(f"ratio reencode/cached: {reencode / cached:.2f}")


if __name__ == "__main__":
    main()
