"""What copying the demo gets, with no model: the demo's actions replayed in each evaluation trial (issue 23).

LIBERO's initial states move the objects only 1-2 cm (grasp_proxy.py's "demo's grasp point" column), so a policy
that reproduced the demo's hand path would already grasp near the right place. This measures that reference on the
same trials contextflow-eval runs (the suite's init states 0..N-1, the same demos), without rendering:

- `replay`: the demo's actions in order, open loop (the hand's own drift from a different start is not corrected);
- `track`: the demo's action at step t plus a proportional correction towards the hand position the demo had at
  step t (position only; rotation and gripper as the demo commanded), so the hand follows the demo's path in the
  robot frame, whatever the start;
- `align`: what `--action-prior demo_path` adds to the model's output, alone (a model whose correction is zero):
  every --replan steps the demo row nearest the robot's state is found (model/prior.py, on the demo subsampled as
  the server sees it) and the demo's actions from that row on run open loop. Stateless, like the model;
- `align_track`: the same with `--action-prior demo_track`'s correction back onto the demo's path.

After the demo's last step both hold the hand still with the demo's last gripper command.

    python -m bench.incontext.replay_baseline --demos runs/evaldemos/demos --trials 20 --out runs/replay.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from contextflow.datasets import task_key
from contextflow.protocol import Episode
from contextflow.robots.libero import LAYOUT as LIBERO
from contextflow.sim_clients.evaluate import load_demos
from contextflow.sim_clients.libero_expert import POS_SCALE
from contextflow.sim_clients.rollout import run_episode
from contextflow.sim_clients.sims import get_sim

HELD_OUT = (("libero_object", "5"), ("libero_object", "7"), ("libero_spatial", "3"), ("libero_spatial", "8"))
SEEN = (("libero_object", "0"), ("libero_object", "4"), ("libero_spatial", "0"), ("libero_spatial", "5"))
MODES = ("replay", "track", "align", "align_track")


class DemoAgent:
    """Plays a demo back: open loop (`gain=0`) or tracking the demo's hand path with proportional `gain`."""

    def __init__(self, demo: Episode, gain: float) -> None:
        self.actions = np.asarray(demo.actions, np.float32)
        self.hand = np.asarray(demo.state, np.float32)[:, :3]  # LIBERO state: eef position first
        self.gain, self.t = gain, 0

    def reset(self, env) -> None:
        self.t = 0

    def act(self, obs: dict) -> np.ndarray:
        t, last = self.t, len(self.actions) - 1
        self.t += 1
        if t > last:
            hold = np.zeros_like(self.actions[-1])
            hold[-1] = self.actions[-1, -1]
            if self.gain:
                hold[:3] = self.gain * (self.hand[-1] - obs["state"][:3]) / POS_SCALE
            return np.clip(hold, -1.0, 1.0)
        action = self.actions[t].copy()
        if self.gain:
            action[:3] += self.gain * (self.hand[t] - np.asarray(obs["state"][:3])) / POS_SCALE
        return np.clip(action, -1.0, 1.0)


class AlignAgent:
    """The demo_path (or with `track`, demo_track) prior as a policy, as model/prior.py computes it on the demo the
    server sees (subsampled; robot units: identity stats): re-aligned every `replan` steps, run open loop between."""

    def __init__(self, demo: Episode, replan: int, track: bool, dwell_m: float = 0.0, hand_m: float | None = None) -> None:
        import torch

        from contextflow.model.normalize import NormStats
        from contextflow.model.prior import demo_path
        from contextflow.protocol.subsample import DemoSpec, subsample_episode

        sub = subsample_episode(demo, DemoSpec())
        self.stats = NormStats.identity(sub.state.shape[1], sub.actions.shape[1])
        state, actions = (torch.from_numpy(np.asarray(x, np.float32))[None] for x in (sub.state, sub.actions))
        ones = lambda x: torch.ones(x.shape[:2], dtype=torch.bool)  # noqa: E731
        self.path = demo_path(state, ones(state), actions, ones(actions), self.stats, LIBERO)
        self.replan, self.track, self.dwell_m, self.hand_m, self.queue = replan, track, dwell_m, hand_m, []

    def reset(self, env) -> None:
        self.queue = []

    def act(self, obs: dict) -> np.ndarray:
        import torch

        from contextflow.model.prior import prior_chunk

        if not self.queue:
            now = torch.from_numpy(np.asarray(obs["state"], np.float32))[None]
            extra = {} if self.hand_m is None else {"hand_m": self.hand_m}
            chunk = prior_chunk(self.path, now, self.stats, self.replan, self.track, self.dwell_m, layout=LIBERO,
                                **extra)[0].numpy()
            self.queue = list(np.clip(chunk, -1.0, 1.0))
        return self.queue.pop(0)


def run(demos_root: Path, tasks, trials: int, seed: int, gain: float, modes, replan: int = 5) -> list[dict]:
    spec = get_sim("libero")
    rows = []
    bar = tqdm(total=len(tasks) * trials * len(modes), desc="replay", unit="trial", dynamic_ncols=True)
    for suite, task in tasks:
        demos = load_demos(demos_root / suite)
        env = spec.make_env(suite, task, (64, 64), render=False, seed=seed)
        demo = demos[task_key(env.prompt)][0]
        for mode in modes:
            if mode.startswith("align"):
                agent = AlignAgent(demo, replan, track=mode == "align_track")
            else:
                agent = DemoAgent(demo, gain if mode == "track" else 0.0)
            wins = []
            for trial in range(trials):
                rec = run_episode(env, trial, agent, render_every=0, keep_images=False)
                wins.append(bool(rec.success))
                bar.update(1)
                bar.set_postfix(task=f"{suite[7:]} {task}", mode=mode, success=f"{sum(wins)}/{len(wins)}")
            rows.append({"suite": suite, "task": task, "prompt": env.prompt, "mode": mode,
                         "successes": int(sum(wins)), "trials": trials, "episodes": wins})
        env.close()
    bar.close()
    return rows


def table(rows: list[dict]) -> str:
    lines = ["| suite | task | mode | success |", "|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['suite']} | {r['task']} {r['prompt'][:48]} | {r['mode']} | {r['successes']}/{r['trials']} |")
    for mode in sorted({r["mode"] for r in rows}):
        sel = [r for r in rows if r["mode"] == mode]
        lines.append(f"| | **all** | {mode} | {sum(r['successes'] for r in sel)}/{sum(r['trials'] for r in sel)} |")
    return "\n".join(lines)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--demos", type=Path, required=True, help="folder with one sub-folder of demo .npz per suite")
    p.add_argument("--trials", type=int, default=20, help="trials per task: init states 0..N-1")
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--gain", type=float, default=1.0, help="`track`: position correction per metre of error")
    p.add_argument("--replan", type=int, default=5, help="`align`: steps between re-alignments (eval's --replan)")
    p.add_argument("--modes", nargs="+", choices=MODES, default=list(MODES))
    p.add_argument("--conditions", nargs="+", choices=("held_out", "seen"), default=["held_out", "seen"])
    p.add_argument("--out", type=Path, help="write the rows as JSON here")
    args = p.parse_args(argv)
    tasks = [t for c in args.conditions for t in (HELD_OUT if c == "held_out" else SEEN)]
    t0 = time.perf_counter()
    rows = run(args.demos, tasks, args.trials, args.seed, args.gain, args.modes, args.replan)
    print(table(rows))
    print(f"{time.perf_counter() - t0:.0f} s")
    if args.out:
        args.out.write_text(json.dumps({"args": {k: str(v) for k, v in vars(args).items()}, "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
