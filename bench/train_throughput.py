"""Training throughput of the `cpu` recipe on a real dataset: samples/s and loss at equal samples, side by side.

    python -m bench.train_throughput --data DATASET [DATASET ...] [--samples 3200] [--threads 1] [--init CKPT]

Each setting trains a fresh `cpu` model (same seed, same data order) with contextflow-train's Trainer for the same
number of samples, then every setting's model is scored on the same held-out batches (fixed samples, noise and
flow times; fp32): quality per sample. Settings:

  baseline     the recipe before this bench: fp32, batch 16, 4 samples per demo, and block D run through the
               transformer once per *sample* (the loss path kept below as `PerSampleDemoLoss`)
  shared_kv    block D's KV computed once per demo and shared by its samples (model.compute_loss today)
  bf16         + bf16 autocast (attention kept in fp32, model/layers.attention)
  b32_spd8     + batch 32, 8 samples per demo
  b32_spd16    + batch 32, 16 samples per demo
  b64_spd16    + batch 64, 16 samples per demo (lr x sqrt 2)

Last line: `ratio best/baseline samples/s: X` for the fastest setting whose loss is within 5% of the baseline's.
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time

import numpy as np
import torch
from torch import nn

from contextflow.model.policy import ContextFlowPolicy
from contextflow.train.recipes import get_recipe
from contextflow.train.sampler import InContextSampler, collate
from contextflow.train.trainer import Trainer

SETTINGS = {
    "baseline": dict(per_sample_demo=True),
    "shared_kv": dict(),
    "bf16": dict(precision="bf16"),
    "b32_spd8": dict(precision="bf16", batch_size=32, samples_per_demo=8),
    "b32_spd16": dict(precision="bf16", batch_size=32, samples_per_demo=16),
    "b64_spd16": dict(precision="bf16", batch_size=64, samples_per_demo=16, lr_scale=math.sqrt(2)),
}


class PerSampleDemoLoss(nn.Module):
    """The baseline's loss path: the demo tokens are gathered per sample and block D runs through the joint
    transformer with every sample (the same loss value as compute_loss; more work)."""

    def __init__(self, policy: ContextFlowPolicy) -> None:
        super().__init__()
        self.policy, self.last_dims = policy, None

    def forward(self, batch) -> torch.Tensor:  # noqa: ANN001
        p = self.policy
        d, d_mask = p.embed_demo(batch.demos)
        idx = batch.demo_index
        d, d_mask = d[idx], d_mask[idx]
        prompt, prompt_mask = batch.demos.prompt_tokens[idx], batch.demos.prompt_mask[idx]
        weight = batch.action_valid[:, :, None].float() * p.head.real_dims(d.device)
        out = p.head.loss(lambda x, s: p.predict_full(d, d_mask, batch.obs, prompt, prompt_mask, x, s),
                          batch.actions, weight)
        self.last_dims = out["loss_dims"]
        return out["loss"]


def fixed_loss(policy: ContextFlowPolicy, sampler: InContextSampler, batches: int, size: int) -> float:
    """Mean fp32 loss over fixed batches of the training episodes (sample numbers far past any training sample's number; fixed noise and times)."""
    policy.eval()
    losses = []
    with torch.no_grad():
        for n in range(batches):
            torch.manual_seed(1000 + n)
            ids = range(10**9 + n * size, 10**9 + (n + 1) * size)
            batch = collate([sampler.sample(k) for k in ids], policy.collator)
            losses.append(float(policy.compute_loss(batch)["loss"]))
    return float(np.mean(losses))


def run(name: str, data: list[str], samples: int, work: str, init: str | None = None, **setting) -> dict:
    per_sample = setting.pop("per_sample_demo", False)
    lr_scale = setting.pop("lr_scale", 1.0)
    base = get_recipe("cpu")
    cfg = base.replace(**setting)
    steps = max(1, samples // cfg.batch_size)
    cfg = cfg.replace(steps=steps, lr=base.lr * lr_scale, warmup_steps=min(base.warmup_steps, steps // 10),
                      save_every=steps, log_every=max(1, steps // 20))
    trainer = Trainer(data, f"{work}/{name}", cfg, split="paper", progress=False, init=init)
    if per_sample:
        trainer._loss_module = trainer.module = PerSampleDemoLoss(trainer.policy)
    t0 = time.perf_counter()
    result = trainer.train()
    seconds = time.perf_counter() - t0
    eval_sampler = InContextSampler(trainer.store, trainer.train_episodes, trainer.model_config.action_horizon,
                                    trainer.sampler.spec, seed=12345, samples_per_demo=4)
    loss = fixed_loss(trainer.policy, eval_sampler, batches=6, size=16)
    trainer.close()
    return {"setting": name, "samples": steps * cfg.batch_size, "samples_per_s": steps * cfg.batch_size / seconds,
            "train_loss_last": result.history[-1]["loss"], "fixed_loss": loss}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", nargs="+", required=True)
    p.add_argument("--samples", type=int, default=3200, help="training samples per setting")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--init", help="start every setting from this checkpoint's weights (fresh optimizer), as a "
                                  "continued run does: quality per sample in the regime the sessions train in")
    p.add_argument("--settings", nargs="*", default=list(SETTINGS), choices=list(SETTINGS))
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    rows = []
    with tempfile.TemporaryDirectory() as work:
        for name in args.settings:
            row = run(name, args.data, args.samples, work, init=args.init, **dict(SETTINGS[name]))
            rows.append(row)
            print(f"{row['setting']:<10} {row['samples']:>6} samples  {row['samples_per_s']:6.1f} samples/s  "
                  f"train loss {row['train_loss_last']:.4f}  fixed-batch loss {row['fixed_loss']:.4f}", flush=True)
    print("\n| setting | samples/s | x baseline | train loss (last) | fixed-batch loss at equal samples |")
    print("|---|---|---|---|---|")
    ref = rows[0]
    for r in rows:
        print(f"| {r['setting']} | {r['samples_per_s']:.1f} | {r['samples_per_s'] / ref['samples_per_s']:.2f} | "
              f"{r['train_loss_last']:.4f} | {r['fixed_loss']:.4f} |")
    ok = [r for r in rows if r["fixed_loss"] <= 1.05 * ref["fixed_loss"]]
    best = max(ok, key=lambda r: r["samples_per_s"])
    print(f"ratio best/baseline samples/s: {best['samples_per_s'] / ref['samples_per_s']:.2f} ({best['setting']})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
