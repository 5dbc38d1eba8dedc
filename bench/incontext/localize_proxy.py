"""The localizer's proxy: how often retarget/localize.py finds the moved object (or destination) within 2 cm of where
the simulator put it, on the held-out tasks' first frames. No rollouts: a reset per trial, so a lever of the
localizer is measured in minutes before the served benchmark (displacement.py) spends an hour on it.

    python -m bench.incontext.localize_proxy --distances 5 10 15 --first-init 20 --seed 11 --sealed \\
        --variant "7 px: OBJECT_RADIUS_M=0.035" --variant "no twin rule: STATIC_WEIGHT=0"

Each trial moves the task's object (`--move target`) or destination by the distance in a seeded direction, as
displacement.py does, and matches the demo's first frame (displacement.py's demos, OUT/demos) against the trial's
first frame through the camera's calibration. `--variant "NAME: KEY=VALUE ..."` sets retarget/localize.py's constants for
one more column (the current code is always the first); every variant sees the same frames. `--calib-noise DEG CM`
(repeatable: one row each) declares the camera's calibration off by one consistent error per task, seeded by
`--calib-seed` (sim_clients/calibration.py, as contextflow-eval --calib-noise), while the images come from the true
camera:

    python -m bench.incontext.localize_proxy --distances 10 --calib-noise 0 0 --calib-noise 1 1 --calib-noise 2 2 \
        --calib-noise 4 4 --variant "refine: REFINE_RADIUS_M=0.06"
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from tqdm import tqdm

from bench.incontext.displacement import IMAGE_SIZE, RENDER_SIZE, record_demos
from bench.incontext.replay_baseline import HELD_OUT
from contextflow.datasets import task_key
from contextflow.retarget import localize
from contextflow.robots.libero import LAYOUT as LIBERO
from contextflow.sim_clients import calibration
from contextflow.sim_clients.displace import Move, Unplaceable
from contextflow.sim_clients.sealed import add_sealed_arg, sealed_or_exit
from contextflow.sim_clients.sims import get_sim

WITHIN_M = 0.02


def parse_variant(text: str) -> tuple[str, dict[str, float]]:
    """'NAME: KEY=VALUE ...' -> (NAME, {KEY: VALUE}); each KEY must be one of retarget/localize.py's constants."""
    name, _, sets = text.partition(":")
    values = {}
    for item in sets.split():
        key, _, value = item.partition("=")
        if not key.isupper() or not hasattr(localize, key):
            raise SystemExit(f"--variant {name!r}: {key!r} is not a constant of retarget/localize.py")
        values[key] = float(value)
    return name.strip(), values


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0], formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=__doc__)
    p.add_argument("--demos", type=Path, default=Path("docs/displacement/demos"), help="displacement.py's OUT/demos")
    p.add_argument("--distances", type=float, nargs="+", default=[5, 10], help="cm")
    p.add_argument("--move", choices=("target", "destination"), default="target")
    p.add_argument("--first-init", type=int, default=0, help="trials use init states FIRST..FIRST+N-1")
    p.add_argument("--trials", type=int, default=20, help="per task and distance")
    p.add_argument("--seed", type=int, default=7, help="the moves' seed")
    p.add_argument("--variant", action="append", default=[], help="'NAME: KEY=VALUE ...' (repeatable)")
    p.add_argument("--calib-noise", type=float, nargs=2, action="append", metavar=("DEG", "CM"),
                   help="the declared calibration off by DEG degrees and CM cm (repeatable; unset: 0 0)")
    p.add_argument("--calib-seed", type=int, default=0, help="seeds each task's calibration error")
    add_sealed_arg(p)
    args = p.parse_args(argv)
    sealed_or_exit("bench.incontext.localize_proxy", args.first_init, args.trials, args.seed, args.sealed)
    noises = [tuple(n) for n in args.calib_noise or [(0.0, 0.0)]]
    variants = [("current", {}), *map(parse_variant, args.variant)]
    current = {k: getattr(localize, k) for _, v in variants for k in v}
    # displacement.py's demos, recorded (expert seed 7, its default) only where missing
    demos, spec = record_demos(args.demos, HELD_OUT, seed=7), get_sim("libero")
    rows = [(d, n) for d in args.distances for n in noises]
    errors = {(row, name, task): [] for row in rows for name, _ in variants for _, task in HELD_OUT}
    bar = tqdm(total=len(args.distances) * len(HELD_OUT) * args.trials, desc="localize", unit="frame",
               dynamic_ncols=True)
    for suite, task in HELD_OUT:
        env = spec.make_env(suite, task, (IMAGE_SIZE, IMAGE_SIZE), render=True, render_size=RENDER_SIZE, fast_render=True)
        demo, positions = demos[task_key(env.prompt)]
        grasp, release = localize.demo_points(demo.state, demo.actions, LIBERO)
        point = grasp if args.move == "target" else np.array([release[0], release[1], grasp[2]])
        # the camera stays put, so the demo's calibration is the env's (contextflow-eval sends it with the demo)
        camera = localize.Camera(env.calibration()["image"], demo.images["image"].shape[1:3])
        declared = {n: localize.Camera(calibration.declared(env.calibration(), n, args.calib_seed, task_key(
            env.prompt))["image"], camera.size) for n in noises}
        for dist in args.distances:
            env.move = Move(**{f"{args.move}_cm": (dist, dist)}, seed=args.seed)
            for trial in range(args.first_init, args.first_init + args.trials):
                bar.update(1)
                try:
                    env.reset(trial)
                except Unplaceable:
                    continue
                body = env.target_and_destination()[args.move == "destination"]
                truth = env.body_pose(body)[0] - np.array(positions[args.move])
                image = env.observation()["images"]["image"]
                for name, values in variants:
                    for key, value in {**current, **values}.items():
                        setattr(localize, key, value)
                    radius = localize.OBJECT_RADIUS_M if args.move == "target" else localize.DESTINATION_RADIUS_M
                    for noise in noises:
                        end = demo.images["image"][-1] if args.move == "target" or localize.REFINE_DESTINATION else None
                        found = localize.find(demo.images["image"][0], image, declared[noise], point, radius,
                                              end) - point
                        errors[(dist, noise), name, task].append(float(np.linalg.norm(found[:2] - truth[:2])))
        env.close()
    bar.close()
    print(f"{args.move} found within {WITHIN_M * 100:.0f} cm (median error, cm), init {args.first_init}-"
          f"{args.first_init + args.trials - 1}, move seed {args.seed}; per task: {', '.join(t for _, t in HELD_OUT)}")
    print("| distance | calibration off | " + " | ".join(name for name, _ in variants) + " |")
    print("|---|---|" + "---|" * len(variants))
    for dist, noise in rows:
        cells = []
        for name, _ in variants:
            per = [np.array(errors[(dist, noise), name, t]) for _, t in HELD_OUT]
            both = np.concatenate(per)
            cells.append(f"{(both < WITHIN_M).sum()}/{len(both)} ({np.median(both) * 100:.1f}): "
                         + " ".join(f"{(e < WITHIN_M).sum()} ({np.median(e) * 100:.1f})" for e in per))
        print(f"| {dist:g} cm | {noise[0]:g} deg, {noise[1]:g} cm | " + " | ".join(cells) + " |")

if __name__ == "__main__":
    main()
