"""Where does the policy go? Held-out (and two seen) LIBERO tasks through contextflow-serve, and per trial: the object
nearest the hand when the gripper first closes, the hand's offset from the task's target object then, and the object
lifted highest (> 4 cm). With --swap each held-out scene is shown the other held-out task of its suite's demo (and
prompt): if the hand then goes where that demo went, the destination comes from the demo, not from the scene.

    python -m bench.incontext.diagnose --server ws://127.0.0.1:8000 --demos runs/s10/demos --out diag.json [--swap]
(bench/incontext/run.sh's demos; docs/history/2026-12-16-where-the-policy-goes-image-shift-more-tasks.md has what it found.)
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from tqdm import tqdm

from contextflow.client import ContextFlowClient
from contextflow.datasets import task_key
from contextflow.sim_clients.evaluate import EvalPolicy, load_demos
from contextflow.sim_clients.rollout import PolicyAgent
from contextflow.sim_clients.sims import get_sim

HELD_OUT = {("libero_object", "5"): "pick up the milk and place it in the basket",
            ("libero_object", "7"): "pick up the tomato sauce and place it in the basket",
            ("libero_spatial", "3"): "pick up the black bowl next to the plate and place it on the plate",
            ("libero_spatial", "8"): "pick up the black bowl on the cookie box and place it on the plate"}
SEEN = (("libero_object", "0"), ("libero_spatial", "0"))
LIFTED_M = 0.04


def trial(env, agent: PolicyAgent, index: int) -> dict:
    env.reset(index)
    agent.reset(env)
    names = list(env.raw.objects_dict)
    target = env.goal()[0][1]
    start = {n: env.body_pose(n)[0][2] for n in names}
    lift = dict.fromkeys(names, 0.0)
    near, offset = None, np.full(3, np.nan)
    while not env.done():
        action = np.asarray(agent.act(env.observation(render=True)), np.float32)
        if near is None and action[-1] > 0:  # the first gripper close
            hand = env.eef_pos()
            near = min(names, key=lambda n: float(np.linalg.norm(env.body_pose(n)[0] - hand)))
            offset = hand - env.body_pose(target)[0]
        env.step(action)
        for n in names:
            lift[n] = max(lift[n], env.body_pose(n)[0][2] - start[n])
    top = max(lift, key=lift.get)
    return {"trial": index, "success": bool(env.success()), "target": target, "first_close_near": near,
            "close_dxy_cm": round(float(np.hypot(*offset[:2])) * 100, 1), "close_dz_cm": round(float(offset[2]) * 100, 1),
            "lifted": top if lift[top] > LIFTED_M else None}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--server", required=True)
    ap.add_argument("--demos", required=True, help="folder with one subfolder of Episode .npz demos per suite")
    ap.add_argument("--out", required=True, help="JSON rows, one per trial")
    ap.add_argument("--trials", type=int, default=3, help="init states 0..N-1 per task")
    ap.add_argument("--swap", action="store_true", help="show each held-out scene the other held-out task's demo")
    args = ap.parse_args()

    spec, client = get_sim("libero"), ContextFlowClient(args.server)
    jobs = [(key, HELD_OUT[key] if args.swap else None) for key in HELD_OUT]
    if not args.swap:
        jobs += [(key, None) for key in SEEN]
    rows = []
    bar = tqdm(total=len(jobs) * args.trials, unit="trial", desc="diagnose")
    for (suite, task), shown in jobs:
        env = spec.make_env(suite, task, tuple(client.meta.image_size), render=True, cameras=tuple(client.meta.cameras),
                            seed=7, render_size=128, fast_render=True)
        demo = load_demos(Path(args.demos) / suite)[task_key(shown or env.prompt)][0]
        client.set_demo(demo)
        for index in range(args.trials):
            agent = PolicyAgent(EvalPolicy(client, shown, 0.0), replan_every=5,
                                seed_for=lambda t, _i=index: _i * 1000 + t)
            rows.append({"suite": suite, "task": env.prompt, "demo": demo.prompt, **trial(env, agent, index)})
            agent.close()
            bar.update(1)
        env.close()
    bar.close()
    client.close()
    Path(args.out).write_text(json.dumps(rows, indent=1))
    for r in rows:
        print(f"{r['task'][:48]:48s} | demo {r['demo'][:36]:36s} | near {r['first_close_near']} "
              f"dxy {r['close_dxy_cm']} dz {r['close_dz_cm']} cm | lifted {r['lifted']} | success {r['success']}")


if __name__ == "__main__":
    main()
