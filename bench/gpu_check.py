"""GPU check of the paper-size model: one prepared run, at most 8 minutes on one H100 (`bash bench/gpu_check.sh`).

The `paper` preset with random weights (timings do not depend on the values), LIBERO geometry: 2 cameras at 224 px
(256 patch tokens each), 8 demo frames, 128 demo states and actions, 48 text tokens, H = 50, K = 10. Prints:
  1. encode_demo: what `set_demo` costs (SigLIP on 2 x 8 frames, the compressors, block D's KV)
  2. latency per 50-action chunk with the demo cached, bf16: eager, then torch.compile (reduce-overhead: CUDA
     graphs); goal <= 25 ms
  3. batched throughput at 1 / 8 / 32 sessions (chunks/s; goal: >= 3x the 1-session rate at 8)
  4. one training step of the paper recipe at batch 32 (LoRA r32 / alpha 32 on the action expert, AdamW, bf16
     autocast, fp32 weights): time and peak memory; if batch 32 does not fit, 32 as micro-batches of 8 or 4
Order: eager serving, the training step, then torch.compile (last: its compile time is the least predictable).
Each section checks the time left (--budget-s) and says when it skips; the goals line is printed after the eager
part and again at the end.
"""

from __future__ import annotations

import argparse
import gc
import sys
import time

import numpy as np
import torch

from bench.model_latency import inputs, make, median_ms
from contextflow.model import build_policy, get_config

T0 = time.monotonic()


def left(budget: float) -> float:
    return budget - (time.monotonic() - T0)


def say(msg: str) -> None:
    print(f"[{time.monotonic() - T0:6.1f} s] {msg}", flush=True)


DEVICE = "cuda"  # --device cpu --preset tiny: a smoke run of this script's code on a CPU box


def free() -> None:
    gc.collect()
    if DEVICE == "cuda":
        torch.cuda.empty_cache()


def batch_ms(p, obs: dict, cache, b: int, repeats: int, warmup: int) -> float:
    """Median ms of one sample_actions call for b sessions sharing one observation and demo cache."""
    obs_b, caches, noise = [obs] * b, [cache] * b, p.make_noise(list(range(b)))
    return median_ms({"s": lambda: p.sample_actions(obs_b, caches, noise)}, DEVICE, repeats, warmup)["s"]


def serving(cfg, budget: float, repeats: int) -> dict[str, float]:
    demo, obs = inputs(cfg, np.random.default_rng(0))
    out: dict[str, float] = {}
    p = make(cfg, DEVICE, torch.bfloat16, None)
    cache = p.encode_demo(demo)
    out["encode_ms"] = median_ms({"e": lambda: p.encode_demo(demo)}, DEVICE, repeats, 2)["e"]
    say(f"1. encode_demo (set_demo): {out['encode_ms']:.1f} ms; demo cache {cache.nbytes / 2**20:.1f} MiB")
    for b in (1, 8, 32):
        if left(budget) < 60:
            say(f"3. batch {b}: skipped (time budget)")
            break
        ms = out[f"eager_b{b}_ms"] = batch_ms(p, obs, cache, b, repeats, warmup=2)
        say(f"{'2' if b == 1 else '3'}. eager bf16, {b:2d} session(s): {ms:8.1f} ms per call, "
            f"{b / ms * 1e3:8.1f} chunks/s ({b * cfg.action_horizon / ms * 1e3:9.0f} actions/s)")
    del p, cache
    free()
    return out


def serving_compiled(cfg, budget: float, repeats: int) -> dict[str, float]:
    demo, obs = inputs(cfg, np.random.default_rng(0))
    out: dict[str, float] = {}
    if left(budget) < 120:
        say("2. torch.compile: skipped (time budget)")
        return out
    say("2. torch.compile (mode reduce-overhead) of the experts and SigLIP: compiling ...")
    p = make(cfg, DEVICE, torch.bfloat16, "reduce-overhead" if DEVICE == "cuda" else "default")
    cache = p.encode_demo(demo)
    for b in (1, 8):
        if left(budget) < 90:
            say(f"   compiled, batch {b}: skipped (time budget)")
            break
        t = time.monotonic()
        batch_ms(p, obs, cache, b, repeats=1, warmup=0)  # compiles this batch size's graphs
        say(f"   compiled batch {b} in {time.monotonic() - t:.0f} s")
        ms = out[f"compiled_b{b}_ms"] = batch_ms(p, obs, cache, b, repeats, warmup=3)
        say(f"{'2' if b == 1 else '3'}. compiled bf16, {b:2d} session(s): {ms:8.1f} ms per call, "
            f"{b / ms * 1e3:8.1f} chunks/s")
    del p, cache
    free()
    return out


def train_step(cfg, budget: float, batch: int = 32) -> dict[str, float]:
    from contextflow.train.lora import apply_lora
    from contextflow.train.recipes import get_recipe

    recipe = get_recipe("paper")
    demo, obs = inputs(cfg, np.random.default_rng(1))
    chunk = np.random.default_rng(2).normal(size=(cfg.action_horizon, cfg.action_dim)).astype(np.float32)
    policy = build_policy(cfg, device=DEVICE).train()
    apply_lora(policy.action_expert, recipe.lora_rank, recipe.lora_alpha)
    params = [p for p in policy.parameters() if p.requires_grad]
    n_all, n_train = sum(p.numel() for p in policy.parameters()), sum(p.numel() for p in params)
    opt = torch.optim.AdamW(params, lr=recipe.lr, betas=recipe.betas, weight_decay=recipe.weight_decay,
                            fused=DEVICE == "cuda" or None)
    say(f"4. training: {n_all / 1e9:.2f} B parameters, {n_train / 1e9:.2f} B trainable (LoRA r{recipe.lora_rank} on "
        f"the action expert); fp32 weights + grads + AdamW moments = {(4 * n_all + 12 * n_train) / 2**30:.1f} GiB")
    out: dict[str, float] = {}
    for micro in (batch, 8, 4):
        if left(budget) < 45:
            say(f"4. micro-batch {micro}: skipped (time budget)")
            break
        accum = batch // micro
        mb = policy.collator.training([obs] * micro, [chunk] * micro, [demo] * micro).to(DEVICE)

        def step() -> None:
            for _ in range(accum):
                with torch.autocast(DEVICE, dtype=torch.bfloat16):
                    loss = policy.compute_loss(mb)["loss"] / accum
                loss.backward()
            torch.nn.utils.clip_grad_norm_(params, recipe.grad_clip)
            opt.step()
            opt.zero_grad(set_to_none=True)

        try:
            if DEVICE == "cuda":
                torch.cuda.reset_peak_memory_stats()
            step()  # warm-up (allocates AdamW state)
            ms = median_ms({"t": step}, DEVICE, 3, 0)["t"]
        except torch.OutOfMemoryError:
            opt.zero_grad(set_to_none=True)
            del mb
            free()
            say(f"4. batch {batch} as {accum} x {micro}: out of memory")
            continue
        peak = torch.cuda.max_memory_allocated() / 2**30 if DEVICE == "cuda" else float("nan")
        out.update(train_ms=ms, train_peak_gib=peak, train_micro=micro)
        say(f"4. training step, batch {batch} ({accum} x {micro}, {recipe.samples_per_demo} sample(s) per demo: "
            f"{batch * 2 * cfg.demo_frames} demo frames through SigLIP): {ms:.0f} ms, peak memory {peak:.1f} GiB")
        break
    del policy, opt, params
    free()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--budget-s", type=float, default=450.0, help="stop starting new sections after this long")
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--skip-train", action="store_true")
    ap.add_argument("--device", default="cuda", help="cuda; cpu only to smoke-test this script (with --preset tiny)")
    ap.add_argument("--preset", default="paper", help="paper; tiny only to smoke-test this script")
    args = ap.parse_args()
    global DEVICE
    DEVICE = args.device
    if DEVICE == "cuda" and not torch.cuda.is_available():
        sys.exit("gpu_check: no CUDA device (this check is for a GPU box; CPU numbers: bench/model_latency.py)")
    torch.backends.cuda.matmul.allow_tf32 = True
    torch.backends.cudnn.allow_tf32 = True
    cfg = get_config(args.preset)
    name = torch.cuda.get_device_name() if DEVICE == "cuda" else "CPU (smoke run: the figures mean nothing)"
    say(f"torch {torch.__version__}, {name}, preset {cfg.preset}: {len(cfg.cameras)} cameras x "
        f"{cfg.vision.num_patches} tokens, {cfg.demo_frames} demo frames, H={cfg.action_horizon}, K={cfg.flow_steps}")
    res = serving(cfg, args.budget_s, args.repeats)
    if not args.skip_train:
        res.update(train_step(cfg, args.budget_s))
    goals(res, "eager")  # printed before compiling: compile time is the least predictable part
    res.update(serving_compiled(cfg, args.budget_s, args.repeats))
    goals(res, "final")


def goals(res: dict[str, float], stage: str) -> None:
    best1 = min(v for k, v in res.items() if k.endswith("_b1_ms")) if any(k.endswith("_b1_ms") for k in res) \
        else float("nan")
    speedup = float("nan")
    for kind in ("compiled", "eager"):
        if f"{kind}_b1_ms" in res and f"{kind}_b8_ms" in res:
            speedup = 8 * res[f"{kind}_b1_ms"] / res[f"{kind}_b8_ms"]
            break
    print(f"goals ({stage}): latency per chunk (cached demo, bf16) {best1:.1f} ms (<= 25: "
          f"{'PASS' if best1 <= 25 else 'FAIL'}); throughput at 8 sessions {speedup:.2f}x of 1 (>= 3: "
          f"{'PASS' if speedup >= 3 else 'FAIL'})", flush=True)


if __name__ == "__main__":
    main()
