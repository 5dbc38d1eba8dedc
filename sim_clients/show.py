"""Show one episode of a sim task: the scripted expert solves it and the two cameras go to an mp4.

    MUJOCO_GL=egl python -m contextflow.sim_clients.show --suite libero_object --task "alphabet soup" --out ep.mp4
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from .collect import episode_rng
from .rollout import ExpertAgent, run_episode
from .sims import SIMS, get_sim, suite_help


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sim", choices=sorted(SIMS), default="libero")
    p.add_argument("--suite", help=suite_help())
    p.add_argument("--task", default="0", help="task index or language")
    p.add_argument("--episode", type=int, default=0, help="init state / layout index")
    p.add_argument("--size", type=int, default=256, help="image size of the video's camera tiles")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="episode.mp4")
    args = p.parse_args(argv)
    spec = get_sim(args.sim)
    suite = spec.check_suite(args.suite)
    task = spec.resolve_task(suite, args.task)
    env = spec.make_env(suite, task, (args.size, args.size), render=True, render_size=args.size, seed=args.seed)
    rec = run_episode(env, args.episode, ExpertAgent(spec.make_expert(env), episode_rng(args.seed, task, args.episode)))
    from .video import write_mp4

    frames = np.concatenate([np.stack(rec.images[c]) for c in env.cameras], axis=2)  # cameras side by side
    write_mp4(args.out, frames, fps=spec.control_hz)
    env.close()
    print(f"{env.prompt!r}: {'success' if rec.success else 'failure'} in {rec.steps} steps -> {args.out}")
    return 0 if rec.success else 1


if __name__ == "__main__":
    sys.exit(main())
