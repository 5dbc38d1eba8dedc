"""Offline in-context check: how far each variant's action chunks are from the expert's on held-out episodes, given
the task's demo and given the demo of the *other* held-out task of the suite. A policy that reads its demo should be
closer with the right one; text-only cannot tell them apart. Runs through contextflow-serve and the client, like the
sim evaluation, so the server's demo preparation is what is measured.

    python -m bench.incontext.offline runs/incontext      # -> OUT/offline.json (report.py adds it as a table)

Inputs: OUT/ckpt/<variant>/, OUT/demos/<suite>/*.npz (the eval demos), OUT/heldout/<suite>/*.npz (other expert
episodes of the held-out tasks). The error is the mean absolute difference over the chunk's first `--horizon` actions
(robot units: OSC delta pose in [-1, 1], gripper -1/+1), at every `--every`-th step of each episode.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from contextflow.client import ContextFlowClient
from contextflow.protocol import Episode
from contextflow.server.launch import start_server, stop_server
from contextflow.sim_clients.evaluate import load_demos  # prompt -> episodes, as the sim evaluation matches demos

SUITES = ("libero_object", "libero_spatial")


def chunk_error(client: ContextFlowClient, demo: Episode, target: Episode, every: int, horizon: int,
                seed: int) -> list[float]:
    """Mean |predicted - expert| over the first `horizon` actions of the chunk, at steps 0, every, 2*every, ..."""
    client.set_demo(demo)
    errors = []
    for t in range(0, target.num_steps - horizon, every):
        obs = {"images": {cam: frames[t] for cam, frames in target.images.items()}, "state": target.state[t]}
        pred = client.infer(obs, seed=seed + t)[:horizon]
        errors.append(float(np.abs(pred - target.actions[t:t + horizon]).mean()))
    return errors


def mean_action_error(out: Path, mean: np.ndarray, every: int, horizon: int) -> float:
    """The same error for a constant chunk of the training data's mean action: the floor a policy must beat."""
    errors = []
    for suite in SUITES:
        for eps in load_demos(out / "heldout" / suite).values():
            for ep in eps:
                errors += [float(np.abs(mean - ep.actions[t:t + horizon]).mean())
                           for t in range(0, ep.num_steps - horizon, every)]
    return float(np.mean(errors))


def evaluate_variant(ckpt: Path, out: Path, every: int, horizon: int, seed: int) -> dict:
    proc, url = start_server(["--ckpt", str(ckpt), "--torch-threads", "1"], echo=False)
    rows = []
    try:
        with ContextFlowClient(url) as client:
            for suite in SUITES:
                demos, targets = load_demos(out / "demos" / suite), load_demos(out / "heldout" / suite)
                tasks = [t for t in targets if t in demos]
                for task in tasks:
                    others = [t for t in tasks if t != task]
                    right, wrong = [], []
                    for ep in targets[task]:
                        right += chunk_error(client, demos[task][0], ep, every, horizon, seed)
                        if others:  # the other held-out task's demo, with this task's prompt kept on the target
                            wrong_demo = demos[others[0]][0]
                            wrong_demo = Episode(wrong_demo.images, wrong_demo.state, wrong_demo.actions, task)
                            wrong += chunk_error(client, wrong_demo, ep, every, horizon, seed)
                    rows.append({"suite": suite, "task": task, "points": len(right),
                                 "right_demo": float(np.mean(right)),
                                 "wrong_demo": float(np.mean(wrong)) if wrong else None})
    finally:
        stop_server(proc)
    return {"tasks": rows, "right_demo": float(np.mean([r["right_demo"] for r in rows])),
            "wrong_demo": float(np.mean([r["wrong_demo"] for r in rows if r["wrong_demo"] is not None]))}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("out", type=Path, help="the run folder (bench/incontext/run.sh's OUT)")
    p.add_argument("--every", type=int, default=8, help="steps between evaluated observations")
    p.add_argument("--horizon", type=int, default=8, help="chunk actions compared (the policy executes 5)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--variants", nargs="*", help="checkpoint folder names under OUT/ckpt (default: all)")
    args = p.parse_args()
    results = {"every": args.every, "horizon": args.horizon, "variants": {}}
    path = args.out / "offline.json"
    if args.variants and path.exists():  # add to (or redo some of) an earlier run with the same settings
        earlier = json.loads(path.read_text())
        if (earlier["every"], earlier["horizon"]) == (args.every, args.horizon):
            results = earlier
    ckpts = sorted(c for c in (args.out / "ckpt").iterdir() if (c / "model.safetensors").exists())
    for ckpt in [c for c in ckpts if not args.variants or c.name in args.variants]:
        res = evaluate_variant(ckpt, args.out, args.every, args.horizon, args.seed)
        results["variants"][ckpt.name] = res
        print(f"{ckpt.name:18s} action error with its demo {res['right_demo']:.4f}, "
              f"with the other task's demo {res['wrong_demo']:.4f}")
    if ckpts:
        stats = json.loads((ckpts[0] / "norm_stats.json").read_text())
        results["mean_action"] = mean_action_error(args.out, np.asarray(stats["action_mean"], np.float32),
                                                   args.every, args.horizon)
        print(f"{'mean action':18s} action error {results['mean_action']:.4f}")
    path.write_text(json.dumps(results, indent=2))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
