"""The demo's joints replayed on ALOHA layouts it was not recorded in: open loop as recorded, and moved to where the
object and the basket are now (retarget/joints.py) by the sim's true displacement and by the localizer's
(retarget/localize.py on the top camera through its calibration). No model: what the demo alone, moved, is worth,
against which a trained policy is judged.

    python -m bench.aloha_retarget --configs unseen --trials 10 --first-trial 200 --seed 11 --sealed --out docs/aloha/retarget.json

Each configuration's demo is the scripted expert's on layout `--demo-layout`; trial i runs on layout i of the
configuration (sim_clients/aloha_suites.py seeds them; the object and the basket both move between layouts). The
columns: `replay` (the demo's actions as recorded), `oracle` (moved by the true displacement), `localized` (moved by
what the localizer reads off the trial's first top image against the demo's, with the scene's calibration).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

from contextflow.retarget.joints import grasp_points, retarget_joints
from contextflow.retarget.localize import Camera, DemoView
from contextflow.robots.aloha import LAYOUT, Kinematics
from contextflow.sim_clients.aloha import make_aloha_env
from contextflow.sim_clients.aloha_expert import make_aloha_expert
from contextflow.sim_clients.aloha_suites import load_splits
from contextflow.sim_clients.sealed import add_sealed_arg, sealed_or_exit, split_record

METHODS = ("replay", "oracle", "localized")
IMAGE = 128  # px: the top camera's image the localizer matches (ALOHA's tables are wide; 64 px is 1.4 cm a pixel)


def run(env, actions: np.ndarray, trial: int) -> bool:
    """Track `actions`, then hold the last one until the episode's cap (the demo ends where its object came to
    rest; a moved one may need a few more steps to settle)."""
    env.reset(trial)
    t = 0
    while not env.done():
        env.step(actions[min(t, len(actions) - 1)])
        t += 1
    return env.success()


def yaw_of(env) -> float:
    """The trial's target object's turn about the vertical (radians), from its free joint's quaternion."""
    q = env.physics.named.data.qpos[env.layout.target]
    return float(2 * np.arctan2(q[6], q[3]))


def park(env) -> None:
    """Take the layout's target object off the table: where the layouts keep unused objects (under it, weightless)."""
    from contextflow.sim_clients import aloha_scenes as scenes
    from contextflow.sim_clients.aloha_suites import suite_items

    physics, target = env.physics, env.layout.target
    items = [scenes.joint_name(k) for k in suite_items(env.task.suite)]
    kind = target.removesuffix("_joint")
    named = physics.named
    with physics.reset_context():
        named.data.qpos[target][:3] = scenes.parked_position(items.index(target), 0.05)
        named.model.body_gravcomp[kind] = 1.0


def configs_of(which: list[str]) -> list[str]:
    """Configuration names from names, `seen` / `unseen` (pick_place's), or SUITE:seen / SUITE:unseen."""
    splits = load_splits()
    out = []
    for w in which:
        suite, _, part = w.rpartition(":") if ":" in w else ("pick_place", "", w)
        out += splits[suite][part] if part in ("seen", "unseen") else [w]
    return out


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0], formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=__doc__)
    p.add_argument("--configs", nargs="+", default=["unseen"],
                   help="configurations, or seen / unseen (pick_place's), or SUITE:seen / SUITE:unseen")
    p.add_argument("--trials", type=int, default=10)
    p.add_argument("--first-trial", type=int, default=100, help="trials run on layouts FIRST..FIRST+N-1")
    p.add_argument("--demo-layout", type=int, default=0)
    p.add_argument("--seed", type=int, default=5, help="the driver's layout seed and the expert's noise")
    p.add_argument("--methods", nargs="*", choices=METHODS, default=list(METHODS),
                   help="which rollouts to run (none: the localizer's estimates and confidence alone)")
    p.add_argument("--absent", action="store_true",
                   help="the trial's target object taken off the table (parked under it) before the localizer looks: "
                        "what the confidence says when the demo's object is not there (implies --methods none)")
    p.add_argument("--image", type=int, default=IMAGE, help="px of the top camera's square image the localizer reads")
    p.add_argument("--turn", action="store_true", help="also turn what goes with the object by how far it turned: "
                   "oracle by the sim's own, localized by the localizer's estimate (retarget/localize.py turn)")
    p.add_argument("--out", type=Path, required=True)
    add_sealed_arg(p)
    args = p.parse_args(argv)
    split = sealed_or_exit("bench.aloha_retarget", args.first_trial, args.trials, args.seed, args.sealed, sim="aloha")
    if args.absent:
        args.methods = []
    kin, rows = Kinematics(), []
    configs = configs_of(args.configs)
    bar = tqdm(total=len(configs) * args.trials, desc="aloha retarget", unit="trial", dynamic_ncols=True)
    for name in configs:
        env = make_aloha_env(name, image_size=(args.image, args.image), cameras=("top",), seed=args.seed)
        env.reset(args.demo_layout)
        expert = make_aloha_expert(env.task)
        expert.reset(env, np.random.default_rng(args.seed))
        first, start, start_yaw = env.render("top"), env.labels(), yaw_of(env)
        actions = []
        while not env.done():
            actions.append(expert.act(env))
            env.step(actions[-1])
        demo_ok, last = env.success(), env.render("top")
        actions = np.array(actions, np.float64)
        grasp, release = grasp_points(actions, LAYOUT, kin)
        view = DemoView("top", Camera(env.calibration()["top"], (args.image, args.image)), first, grasp, release, last)
        for trial in range(args.first_trial, args.first_trial + args.trials):
            env.reset(trial)
            if args.absent:
                park(env)
            now = env.labels()
            truth = {k: np.asarray(now[k], np.float64) - np.asarray(start[k], np.float64)
                     for k in ("target_pos", "destination_pos")}
            image = env.render("top")
            found = view.localize({"top": image}, turned=args.turn)
            true_yaw, found_yaw = yaw_of(env) - start_yaw, found.yaw
            moves = {"oracle": (truth["target_pos"] * [1, 1, 0], truth["destination_pos"] * [1, 1, 0],
                                true_yaw if args.turn else 0.0),
                     "localized": (found.d_obj, found.d_dest, found_yaw)}
            row = {"config": name, "trial": trial, "demo_success": bool(demo_ok),
                   "true_object_m": truth["target_pos"].round(4).tolist(),
                   "found_object_m": np.round(found.d_obj, 4).tolist(),
                   "true_destination_m": truth["destination_pos"].round(4).tolist(),
                   "found_destination_m": np.round(found.d_dest, 4).tolist(),
                   "true_yaw_rad": round(true_yaw, 4), "found_yaw_rad": round(found_yaw, 4),
                   "confidence": found.confidence()}
            if "replay" in args.methods:
                row["replay"] = run(env, actions, trial)
            for method, (d_obj, d_dest, yaw) in moves.items():
                if method in args.methods:
                    row[method] = run(env, retarget_joints(actions, LAYOUT, kin, d_obj, d_dest, yaw=yaw).actions, trial)
            rows.append(row)
            bar.update(1)
        env.close()
    bar.close()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"command": " ".join(["python -m bench.aloha_retarget", *sys.argv[1:]]),
                                    "split": split_record(split), "rows": rows}, indent=1) + "\n")
    methods = [m for m in METHODS if m in args.methods]
    print("| configuration | " + " | ".join(methods) + " | localizer error (median cm) |")
    print("|---|" + "---|" * (len(methods) + 1))
    for name in [*configs, "pooled"]:
        sel = [r for r in rows if name in ("pooled", r["config"])]
        err = [np.linalg.norm(np.subtract(r["found_object_m"], r["true_object_m"])[:2]) * 100 for r in sel]
        print(f"| {name} | " + " | ".join(f"{sum(r[m] for r in sel)}/{len(sel)}" for m in methods)
              + f" | {np.median(err):.1f} |")


if __name__ == "__main__":
    main()
