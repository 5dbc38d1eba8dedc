"""Does the policy know where the demo's object is? A run trained with the aux heads (train/aux.py) is asked, on
labelled expert episodes of seen and held-out tasks, where the object the demo grasps is relative to the hand (block
S's features through the trained `pos` head) and which image patches show it (the `role` head on the demo-aware patches). Each frame's demo is
another episode of its task, as in training.

    python -m bench.incontext.aux_probe --run runs/s16b/ckpt/contextflow \\
        --data runs/heldout_labels/libero_object runs/heldout_labels/libero_spatial --samples 64

Prints per task: the median error (cm) of the predicted target position (over all frames, and over the frames
before the expert's first close, while the object still stands where the scene put it), and the share of the patches mostly
showing the target (label share > 1/2) that the role head calls target. A run's seen tasks against its held-out
ones say whether the features that localize the object carry over to objects it never grasped.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file

from contextflow.datasets import SEG_ROLES, EpisodeStore, open_dataset
from contextflow.model import load_checkpoint
from contextflow.protocol import DemoSpec
from contextflow.train.aux import POS_UNIT_M, AuxHeads, collate_labels, patch_histograms
from contextflow.train.sampler import InContextSampler, collate
from contextflow.train.state import latest_step_folder

TARGET = SEG_ROLES.index("target")


def load_run(run: Path):
    step = latest_step_folder(run)
    policy = load_checkpoint(step).eval()
    cfg = policy.config
    weights = load_file(str(step / "train_state" / "weights.safetensors"))
    aux = {k[len("aux."):]: v for k, v in weights.items() if k.startswith("aux.")}
    if not aux:
        raise SystemExit(f"{run}: trained without the --aux-* heads: nothing to probe")
    heads = AuxHeads(cfg.context.width, cfg.action.width, policy.vision.grid)
    heads.load_state_dict(aux, strict=True)
    return policy, heads.eval(), step


@torch.no_grad()
def probe(policy, heads: AuxHeads, data: list[str], samples: int, seed: int) -> dict[str, dict]:
    cfg = policy.config
    reader = open_dataset(data)
    store = EpisodeStore(reader, cfg.image_size, 1 << 30)
    spec = DemoSpec(cfg.demo_frames, cfg.demo_states, cfg.demo_actions)
    out = {}
    for task in reader.tasks:
        eps = [e.index for e in reader.episodes if e.task == task]
        sampler = InContextSampler(store, eps, cfg.action_horizon, spec, seed=seed, samples_per_demo=8, labels=True)
        batch = [sampler.sample(k) for k in range(samples)]
        tb = collate(batch, policy.collator)
        labels = collate_labels([s.labels for s in batch], cfg.cameras, cfg.image_size)
        feats = policy.compute_loss(tb, features=True)["features"]
        pred = heads.pos(feats["state"].float())[:, :3] * POS_UNIT_M
        err_cm = (pred - labels.pos[:, :3] * POS_UNIT_M).norm(dim=-1) * 100
        # before the expert's first close the object is still where it was placed: the part that needs finding
        first_close = {e: int(np.argmax(store.low_dim(e)[1][:, -1] > 0)) for e in eps}
        before = torch.tensor([s.frame < first_close[s.episode] for s in batch])
        shares = patch_histograms(labels.seg, policy.vision.grid, len(SEG_ROLES))[..., TARGET]  # [B, C, P]
        mostly = shares > 0.5
        called = heads.role(feats["obs_patches"]).argmax(-1) == TARGET
        out[task] = {"pos_err_cm_median": float(err_cm.median()), "before_close": int(before.sum()),
                     "pos_err_cm_median_before_close": float(err_cm[before].median()) if before.any() else None,
                     "distance_cm_median_before_close": float((labels.pos[before, :3] * POS_UNIT_M).norm(dim=-1)
                                                              .median() * 100) if before.any() else None,
                     "target_patches": int(mostly.sum()),
                     "target_patches_called_target": float(called[mostly].float().mean())
                     if mostly.any() else None,
                     "distance_cm_median": float((labels.pos[:, :3] * POS_UNIT_M).norm(dim=-1).median() * 100)}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", required=True, help="a contextflow-train --out folder trained with --aux-*")
    ap.add_argument("--data", nargs="+", required=True, help="labelled datasets (contextflow-collect --labels)")
    ap.add_argument("--samples", type=int, default=64, help="frames per task")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    policy, heads, step = load_run(Path(args.run))
    rows = probe(policy, heads, args.data, args.samples, args.seed)
    print(f"{step}: {args.samples} frames per task")
    print("| task | target's distance from the hand, median cm: all frames / before the first close | predicted "
          "position's error, median cm: all / before the close (frames) | patches mostly target | of them called "
          "target |")
    print("|---|---|---|---|---|")
    fmt = lambda v: "-" if v is None else f"{v:.1f}"  # noqa: E731
    for task, r in rows.items():
        called = "-" if r["target_patches_called_target"] is None else f"{r['target_patches_called_target']:.0%}"
        print(f"| {task} | {r['distance_cm_median']:.1f} / {fmt(r['distance_cm_median_before_close'])} | "
              f"{r['pos_err_cm_median']:.1f} / {fmt(r['pos_err_cm_median_before_close'])} ({r['before_close']}) | "
              f"{r['target_patches']} | {called} |")


if __name__ == "__main__":
    main()
