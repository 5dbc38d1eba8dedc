"""Grasp-point proxy (issue 23, part 1): how far from the scripted expert's first grasp the policy's chunk closes the
gripper, on expert episodes: a much cheaper signal than a 20-trial evaluation.

For each task and expert episode (env.reset(index), the expert with episode_rng(seed, task, index), as
contextflow-collect runs it) the expert's first gripper close (action[-1] > 0) is at step t_c, the hand then at
env.eef_pos(). At each probe frame t = t_c - offset (clipped at 0; default offsets 40, 35, 30: from 20 steps before
the close on, the hand is within a few cm anyway and every closing chunk scores well) the sim is re-created by
resetting and replaying the expert's executed actions up to t (no rendering; the replay is checked against the hand
path of the expert's run), that one frame is rendered as evaluation renders it, the policy is asked for a chunk given
the demo, and the chunk runs open loop until its first close command (or its end). Per task: the close rate (probes
whose chunk closes at all), the distance (cm) between the hand at the predicted close and at the expert's close
(median and mean over closing probes), and a combined median that counts a chunk that never closes by the hand's
distance at its end (so never closing cannot game it). For reference, how far the demo's own grasp point (the hand at
its first close) is from the expert's close: what copying the demo would score (retarget/localize.py demo_points).

Three conditions: held-out tasks with their own demo, held-out tasks with the other held-out task of the suite's
demo and prompt (diagnose.py --swap), seen tasks with their own demo. Demos are bench/incontext/run.sh's `demos`.

    python -m bench.incontext.grasp_proxy --ckpt checkpoints/default --demos runs/grasp_proxy/demos --out p.json
    python -m bench.incontext.grasp_proxy --ckpt checkpoints/default --random ...   # untrained weights, same config
    python -m bench.incontext.grasp_proxy --tables p.json                           # the tables again

The policy runs in-process (one torch thread) behind the server's own preparation: parse_episode /
parse_observation with the metadata contextflow-serve would publish, then encode_demo / sample_actions, noise from
make_noise(seed) as the server draws it.
"""

from __future__ import annotations

import argparse
import json
import time
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
from tqdm import tqdm

from contextflow.datasets import task_key
from contextflow.protocol import Episode
from contextflow.sim_clients.collect import episode_rng
from contextflow.sim_clients.evaluate import load_demos
from contextflow.sim_clients.libero import find_task
from contextflow.sim_clients.rollout import ExpertAgent
from contextflow.sim_clients.sims import get_sim

# (suite, task): the held-out task of the same suite whose demo the wrong-demo condition shows
HELD_OUT = {("libero_object", "5"): "7", ("libero_object", "7"): "5",
            ("libero_spatial", "3"): "8", ("libero_spatial", "8"): "3"}
SEEN = (("libero_object", "0"), ("libero_object", "4"), ("libero_spatial", "0"), ("libero_spatial", "5"))
CONDITIONS = ("held_out", "wrong_demo", "seen")
REPLAY_TOL_M = 1e-6  # the replayed hand must be where the expert's run had it


@dataclass
class ExpertRun:
    """The expert's episode up to and including its first close command."""

    index: int
    actions: np.ndarray  # [t_c + 1, action_dim] executed actions; the last one is the first close
    hand: np.ndarray  # [t_c + 1, 3] eef position before each of them; the last one is the expert's close point

    @property
    def close_step(self) -> int:
        return len(self.actions) - 1

    @property
    def close_pos(self) -> np.ndarray:
        return self.hand[-1]


def expert_until_close(env, expert, seed: int, task: str, index: int) -> ExpertRun | None:
    """Run the expert from episode `index` until its first close; None if it never closes within max_steps."""
    env.reset(index)
    agent = ExpertAgent(expert, episode_rng(seed, task, index))
    agent.reset(env)
    actions, hand = [], []
    while not env.done():
        action = np.asarray(agent.act(env.observation(render=False)), np.float32)
        actions.append(action)
        hand.append(env.eef_pos())
        if action[-1] > 0:
            return ExpertRun(index, np.stack(actions), np.stack(hand))
        env.step(action)
    return None


def probe_frames(close_step: int, offsets: list[int]) -> list[int]:
    return sorted({max(close_step - o, 0) for o in offsets})


def probe(env, run: ExpertRun, t: int, chunk_for: Callable[[dict], np.ndarray]) -> dict:
    """Re-create frame t of `run`, ask chunk_for(observation) for a chunk, run it until its first close."""
    env.reset(run.index)
    for action in run.actions[:t]:
        env.step(action)
    drift = float(np.linalg.norm(env.eef_pos() - run.hand[t]))
    if drift > REPLAY_TOL_M:
        raise RuntimeError(f"replaying episode {run.index} to step {t} put the hand {drift * 100:.4f} cm from the "
                           "expert's run: the sim is not deterministic here")
    chunk = np.asarray(chunk_for(env.observation(render=True)), np.float32)
    closed_at = None
    for k, action in enumerate(chunk):
        if action[-1] > 0:
            closed_at = k
            break
        env.step(action)
    return {"episode": run.index, "t": t, "offset": run.close_step - t, "closes": closed_at is not None,
            "close_k": closed_at, "dist_cm": float(np.linalg.norm(env.eef_pos() - run.close_pos) * 100)}


def summarize(rows: list[dict]) -> dict:
    """close rate; median / mean cm over closing probes; combined median over all (chunk end when none closed),
    also per probe offset (the far probes say where the policy goes, the near ones little more than the state)."""
    closed = [r["dist_cm"] for r in rows if r["closes"]]
    every = [r["dist_cm"] for r in rows]
    offsets = sorted({r["offset"] for r in rows}, reverse=True)
    ref = {f"{k}_median": float(np.median([r[k] for r in rows]))
           for k in ("demo_grasp_cm",) if rows and all(k in r for r in rows)}
    return {"probes": len(rows), "close_rate": len(closed) / max(len(rows), 1), **ref,
            "median_cm": float(np.median(closed)) if closed else None,
            "mean_cm": float(np.mean(closed)) if closed else None,
            "combined_median_cm": float(np.median(every)) if every else None,
            "combined_median_cm_by_offset": {str(o): float(np.median([r["dist_cm"] for r in rows if r["offset"] == o]))
                                             for o in offsets}}


def summaries(rows: list[dict], conditions) -> dict[str, list[dict]]:
    """Per condition: one summary per (task, demo), then "all" pooled over them."""
    out = {}
    for c in conditions:
        mine = [r for r in rows if r["condition"] == c]
        keys = list(dict.fromkeys((r["task"], r["demo"]) for r in mine))
        out[c] = [{"task": t, "demo": d, **summarize([r for r in mine if (r["task"], r["demo"]) == (t, d)])}
                  for t, d in keys]
        out[c].append({"task": "all", "demo": "", **summarize(mine)})
    return out


class InProcessPolicy:
    """A policy behind the server's own demo and observation preparation, in this process."""

    def __init__(self, policy) -> None:
        from contextflow.server.app import metadata_for
        from contextflow.server.config import ServerConfig
        from contextflow.server.loading import LoadedPolicy

        self.policy = policy
        self.meta = metadata_for(LoadedPolicy(policy, "trained", "grasp proxy", "fp32"), ServerConfig())
        self.cache, self.prompt = None, ""

    def set_demo(self, demo: Episode) -> None:
        from contextflow.protocol.messages import parse_episode

        episode = parse_episode(demo.to_wire(), self.meta)
        self.cache, self.prompt = self.policy.encode_demo(episode.to_wire()), episode.prompt
        self.demo_grasp = demo_grasp_point(episode)

    def infer(self, obs: dict, seed: int) -> np.ndarray:
        from contextflow.protocol.messages import parse_observation

        o = parse_observation({**obs, "prompt": self.prompt}, self.meta)  # the demo's task string (swap: its own)
        return self.policy.sample_actions([o.to_model(self.prompt)], [self.cache],
                                          noise=self.policy.make_noise([seed]))[0]


def demo_grasp_point(episode: Episode) -> np.ndarray:
    """Where the demo (as the model sees it: subsampled) has the hand when it first closes the gripper, world xyz
    (retarget/localize.py demo_points, LIBERO's layout; the demo's last position if it never closes): the reference
    "copy the demo's grasp point" is measured by."""
    from contextflow.retarget.localize import demo_points

    from contextflow.robots.libero import LAYOUT

    points = demo_points(episode.state, episode.actions, LAYOUT)
    return np.asarray(episode.state[-1, :3] if points is None else points[0], np.float64)


def load_policy(ckpt: Path, random: bool):
    from contextflow.model import build_policy, load_checkpoint
    from contextflow.model.config import ModelConfig
    from contextflow.model.normalize import NormStats

    if not random:
        return load_checkpoint(ckpt)
    config = ModelConfig.from_dict(json.loads((ckpt / "config.json").read_text()))
    stats = NormStats.from_dict(json.loads((ckpt / "norm_stats.json").read_text()))
    return build_policy(config, stats, seed=0)


def noise_seed(seed: int, task: str, index: int, t: int) -> int:
    return int(np.random.SeedSequence([seed, zlib.crc32(task.encode()), index, t]).generate_state(1)[0] % 2**31)


def short(prompt: str) -> str:
    """'pick up the milk and place it in the basket' -> 'milk'."""
    return prompt.removeprefix("pick up the ").split(" and place")[0]


def table(name: str, rows: list[dict]) -> str:
    def cm(x):
        return "-" if x is None else f"{x:.1f}"

    offsets = list(rows[-1]["combined_median_cm_by_offset"])
    lines = [f"{name}:", "| task | demo | probes | close rate | median cm | mean cm | combined median cm | "
             f"combined median cm at t_c - {' / '.join(offsets)} | demo's grasp point, cm |",
             "|---|---|---|---|---|---|---|---|---|"]
    for s in rows:
        by = " / ".join(cm(s["combined_median_cm_by_offset"].get(o)) for o in offsets)
        lines.append(f"| {short(s['task'])} | {short(s['demo'])} | {s['probes']} | {s['close_rate']:.0%} | "
                     f"{cm(s['median_cm'])} | {cm(s['mean_cm'])} | {cm(s['combined_median_cm'])} | {by} | "
                     f"{cm(s.get('demo_grasp_cm_median'))} |")
    return "\n".join(lines)


def report(result: dict) -> None:
    for c, rows in result["summaries"].items():
        print(table(c, rows) + "\n")
    print(f"{result['weights']} {result['ckpt']}: {result['seconds']:.0f} s")
    s = {c: rows[-1] for c, rows in result["summaries"].items()}
    far = max(result["offsets"])
    print(f"combined median cm, all probes (at t_c - {far}): " + ", ".join(
        f"{c} {s[c]['combined_median_cm']:.1f} ({s[c]['combined_median_cm_by_offset'][str(far)]:.1f})" for c in s))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ckpt", type=Path, default=Path("checkpoints/default"))
    ap.add_argument("--random", action="store_true", help="untrained weights of --ckpt's config and norm stats")
    ap.add_argument("--demos", type=Path, help="one subfolder of Episode .npz demos per suite")
    ap.add_argument("--out", type=Path, help="JSON: every probe and the summaries")
    ap.add_argument("--tables", type=Path, help="only print the tables of an earlier --out JSON")
    ap.add_argument("--episodes", type=int, default=5, help="expert episodes per task")
    ap.add_argument("--first-episode", type=int, default=0, help="init state of the first expert episode")
    ap.add_argument("--offsets", type=int, nargs="+", default=[40, 35, 30],
                    help="probe at t_c - offset (nearer probes add little: docs/history/2026-12-17-grasp-proxy.md)")
    ap.add_argument("--seed", type=int, default=0, help="the expert's episode_rng seed (collection's --seed 0)")
    ap.add_argument("--noise-seed", type=int, default=0, help="seeds the flow noise per (task, episode, frame)")
    ap.add_argument("--conditions", nargs="+", choices=CONDITIONS, default=list(CONDITIONS))
    ap.add_argument("--image-size", type=int, help="default: the model's")
    ap.add_argument("--render-size", type=int, default=128)
    ap.add_argument("--no-fast-render", dest="fast_render", action="store_false")
    args = ap.parse_args()
    if args.tables:
        result = json.loads(args.tables.read_text())
        report({**result, "summaries": summaries(result["probes"], list(result["summaries"]))})
        return
    if args.demos is None or args.out is None:
        ap.error("--demos and --out are required (unless --tables)")

    import torch

    torch.set_num_threads(1)
    started = time.perf_counter()
    policy = InProcessPolicy(load_policy(args.ckpt, args.random))
    meta, spec = policy.meta, get_sim("libero")
    image_size = (args.image_size,) * 2 if args.image_size else tuple(meta.image_size)
    scenes = []  # (suite, task, [(condition, the task whose demo it is shown)])
    if {"held_out", "wrong_demo"} & set(args.conditions):
        scenes += [(s, t, [(c, t if c == "held_out" else other) for c in ("held_out", "wrong_demo")
                           if c in args.conditions]) for (s, t), other in HELD_OUT.items()]
    if "seen" in args.conditions:
        scenes += [(s, t, [("seen", t)]) for s, t in SEEN]
    n_probes = sum(len(c) for *_, c in scenes) * args.episodes * len(args.offsets)
    bar = tqdm(total=n_probes, unit="probe", desc="grasp proxy", dynamic_ncols=True)
    rows = []
    for suite, task, jobs in scenes:
        env = spec.make_env(suite, task, image_size, render=True, cameras=tuple(meta.cameras), seed=args.seed,
                            render_size=args.render_size, fast_render=args.fast_render)
        expert = spec.make_expert(env)
        demos = load_demos(args.demos / suite)
        runs, index = [], args.first_episode
        while len(runs) < args.episodes and index < args.first_episode + 2 * args.episodes:  # skip a no-close run
            run = expert_until_close(env, expert, args.seed, task, index)
            runs += [run] if run is not None else []
            index += 1
        for condition, demo_task in jobs:
            demo = demos[task_key(find_task(suite, demo_task).language)][0]
            policy.set_demo(demo)
            for run in runs:
                for t in probe_frames(run.close_step, args.offsets):
                    seed = noise_seed(args.noise_seed, f"{suite}/{task}", run.index, t)
                    row = probe(env, run, t, lambda obs, _s=seed: policy.infer(obs, _s))
                    rows.append({"condition": condition, "suite": suite, "task": env.prompt, "demo": demo.prompt,
                                 "expert_close_step": run.close_step, **row,
                                 "demo_grasp_cm": float(np.linalg.norm(policy.demo_grasp - run.close_pos) * 100)})
                    bar.update(1)
        env.close()
    bar.close()
    seconds = time.perf_counter() - started
    result = {"ckpt": str(args.ckpt), "weights": "random" if args.random else "trained", "episodes": args.episodes,
              "first_episode": args.first_episode, "offsets": args.offsets, "seed": args.seed,
              "noise_seed": args.noise_seed, "render_size": args.render_size, "fast_render": args.fast_render,
              "image_size": list(image_size), "seconds": round(seconds, 1),
              "summaries": summaries(rows, args.conditions), "probes": rows}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1))
    report(result)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
