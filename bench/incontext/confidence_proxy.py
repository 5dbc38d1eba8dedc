"""The localizer's confidence on the held-out tasks' first frames: what `retarget/localize.py` `match` reports (the
patch's score and its margin over the second peak) when the object is there, moved or not, and when it is gone.
No rollouts: a reset and a render per trial.

    python -m bench.incontext.confidence_proxy --first-init 0 --trials 20 --seed 7 --out docs/confidence/tuning.json
    python -m bench.incontext.confidence_proxy --first-init 40 --trials 10 --seed 13 --sealed --out docs/confidence/standing.json

Conditions per task and init state: `moved` (the task's object moved --distance cm in a seeded direction, as
displacement.py moves it), `unmoved` (the layout as LIBERO puts it), `removed` (the object taken off the table: its
bodies sunk 2 m under the floor, the rest as the layout has it) and `empty` (the object and its destination both
gone). Each row records the object's and the destination's match and the error of the object's estimate against the
sim's truth. `--thresholds` reads a results file and prints the status table for given thresholds.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

from bench.incontext.displacement import IMAGE_SIZE, RENDER_SIZE, record_demos
from bench.incontext.replay_baseline import HELD_OUT
from contextflow.datasets import task_key
from contextflow.retarget import localize
from contextflow.robots.libero import LAYOUT as LIBERO
from contextflow.sim_clients.displace import Move, Unplaceable, _free_joint
from contextflow.sim_clients.sealed import add_sealed_arg, sealed_or_exit, split_record

CONDITIONS = ("moved", "unmoved", "removed", "empty")


def sink(env, names: list[str]) -> None:
    """Take objects off the table: each body group 2 m under the floor, out of every camera's view."""
    from contextflow.sim_clients.displace import Placer

    sim, placer = env.raw.sim, Placer(env)
    for name in names:
        for body in placer.group(name):
            qpos, dof = _free_joint(env, body)
            sim.data.qpos[qpos + 2] -= 2.0
            sim.data.qvel[dof:dof + 6] = 0.0
    sim.forward()


def measure(args) -> list[dict]:
    from contextflow.sim_clients.sims import get_sim

    demos, spec = record_demos(args.demos, HELD_OUT, seed=7), get_sim("libero")
    rows = []
    bar = tqdm(total=len(HELD_OUT) * args.trials * len(CONDITIONS), desc="confidence", unit="frame",
               dynamic_ncols=True)
    for suite, task in HELD_OUT:
        env = spec.make_env(suite, task, (IMAGE_SIZE, IMAGE_SIZE), render=True, render_size=RENDER_SIZE,
                            fast_render=True)
        demo, positions = demos[task_key(env.prompt)]
        grasp, release = localize.demo_points(demo.state, demo.actions, LIBERO)
        foot = np.array([release[0], release[1], grasp[2]])
        camera = localize.Camera(env.calibration()["image"], demo.images["image"].shape[1:3])
        first = demo.images["image"][0]
        for trial in range(args.first_init, args.first_init + args.trials):
            for condition in CONDITIONS:
                bar.update(1)
                env.move = Move(target_cm=(args.distance, args.distance), seed=args.seed) \
                    if condition == "moved" else None
                try:
                    env.reset(trial)
                except Unplaceable:
                    continue
                target, destination = env.target_and_destination()
                if condition in ("removed", "empty"):
                    sink(env, [target] if condition == "removed" else [target, destination])
                image = env.observation()["images"]["image"]
                obj = localize.match(first, image, camera, grasp, localize.OBJECT_RADIUS_M)
                dest = localize.match(first, image, camera, foot, localize.DESTINATION_RADIUS_M)
                truth = env.body_pose(target)[0] - np.array(positions["target"])
                row = {"task": f"{suite}/{task}", "init": trial, "condition": condition,
                       "object": obj.to_dict(), "destination": dest.to_dict()}
                if condition in ("moved", "unmoved"):
                    row["object_error_m"] = round(float(np.linalg.norm((obj.point - grasp)[:2] - truth[:2])), 4)
                rows.append(row)
        env.close()
    bar.close()
    return rows


def statuses(rows: list[dict]) -> None:
    """Each condition's statuses under the served thresholds (model/sampling.py's SamplingConfig defaults)."""
    from contextflow.model.sampling import SamplingConfig
    from contextflow.retarget.localize import Localization, Match

    trust = SamplingConfig().trust()
    print(f"statuses with the served thresholds {trust}")
    print("| condition | trials | found | uncertain | not_found | found and within 2 cm |")
    print("|---|---|---|---|---|---|")
    for c in CONDITIONS:
        sel = [r for r in rows if r["condition"] == c]
        status = [Localization(None, None, *(Match(None, **r[k]) for k in ("object", "destination"))).status(trust)
                  for r in sel]
        near = sum(s == "found" and r.get("object_error_m", 1.0) < 0.02 for s, r in zip(status, sel))
        print(f"| {c} | {len(sel)} | " + " | ".join(str(status.count(s)) for s in localize.STATUSES)
              + (f" | {near} |" if c in ("moved", "unmoved") else " | - |"))


def summary(rows: list[dict]) -> None:
    print("| condition | trials | object score: median (min-max) | object margin: median (min-max) |")
    print("|---|---|---|---|")
    for c in CONDITIONS:
        sel = [r for r in rows if r["condition"] == c]
        if not sel:
            continue
        s = np.array([r["object"]["score"] for r in sel])
        m = np.array([r["object"]["margin"] for r in sel])
        print(f"| {c} | {len(sel)} | {np.median(s):.3f} ({s.min():.3f}-{s.max():.3f}) | "
              f"{np.median(m):.3f} ({m.min():.3f}-{m.max():.3f}) |")


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0], formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=__doc__)
    p.add_argument("--demos", type=Path, default=Path("docs/displacement/demos"), help="displacement.py's OUT/demos")
    p.add_argument("--distance", type=float, default=10.0, help="cm, the `moved` condition")
    p.add_argument("--first-init", type=int, default=0, help="trials use init states FIRST..FIRST+N-1")
    p.add_argument("--trials", type=int, default=20, help="init states per task")
    p.add_argument("--seed", type=int, default=7, help="the moves' seed")
    p.add_argument("--out", type=Path, required=True, help="results file (json)")
    p.add_argument("--report", action="store_true", help="print the tables of an existing --out file, measure nothing")
    add_sealed_arg(p)
    args = p.parse_args(argv)
    if args.report:
        rows = json.loads(args.out.read_text())["rows"]
        summary(rows)
        statuses(rows)
        return
    split = sealed_or_exit("bench.incontext.confidence_proxy", args.first_init, args.trials, args.seed, args.sealed)
    rows = measure(args)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"command": " ".join(["python -m bench.incontext.confidence_proxy", *sys.argv[1:]]),
                                    "first_init": args.first_init, "trials": args.trials, "seed": args.seed,
                                    "split": split_record(split),
                                    "distance_cm": args.distance, "rows": rows}, indent=1) + "\n")
    summary(rows)
    statuses(rows)


if __name__ == "__main__":
    main()
