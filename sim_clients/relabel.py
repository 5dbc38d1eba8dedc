"""Simulator labels for a dataset collected without them, by replaying its episodes (`contextflow-collect` is
deterministic: episode k of a task is the expert from init state k with noise seeded by (seed, task, k)).

    python -m contextflow.sim_clients.relabel data/incontext/libero_object runs/relabeled/libero_object \\
        --start-index 20

Each task's episodes are replayed from --start-index on, skipping the indices whose replay fails as the collector
skipped them; every replayed episode must reproduce the dataset's states (to STATE_ATOL, and its length to
MAX_EXTRA_STEPS), else nothing is written and the error names the episode. Replays render only the labels (no camera
images). The copy holds the same frames, videos and metadata plus the `label.*` columns (LABEL_PREFIX).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from ..datasets import LABEL_PREFIX, open_dataset
from ..datasets.lerobot_writer import add_frame_columns
from .collect import episode_rng
from .rollout import ExpertAgent, run_episode
from .sims import get_sim, select_tasks


# A soft reset leaves the solver a little of the last episode, so a replay can differ in the last float bits late in
# an episode (seen: 7e-9) and, rarely, end a step earlier or later (seen: 125 steps for 124, the success predicate
# met one step apart); a real mismatch (other code, other settings) is centimetres off from early on. Within these
# bounds the labels are those of the replay, the last one held for a frame the replay lacks.
STATE_ATOL = 1e-3
MAX_EXTRA_STEPS = 2


class ReplayMismatch(ValueError):
    pass


def relabel(src: str | Path, dst: str | Path, start_index: int, overwrite: bool = False,
            progress: bool = True) -> dict:
    from tqdm import tqdm

    src = Path(src)
    collected = json.loads((src / "meta" / "collect.json").read_text())
    spec = get_sim(collected["sim"])
    suite = collected["suite"]
    reader = open_dataset(src)
    by_task: dict[str, list[int]] = {}
    for e in reader.episodes:
        by_task.setdefault(e.task, []).append(e.index)
    columns: dict[int, dict[str, np.ndarray]] = {}
    bar = tqdm(total=len(reader.episodes), desc=f"relabel {src.name}", unit="ep", disable=not progress)
    for row in collected["tasks"]:
        task = select_tasks(spec, suite, [row["id"]])[0]
        env = spec.make_env(suite, task, tuple(collected["image_size"]), render=True, seed=collected["seed"],
                            render_size=collected["render_size"], fast_render=collected["fast_render"])
        expert = spec.make_expert(env)
        index, limit = start_index, start_index + row["kept"] + row["failed"]
        for ep in by_task.get(env.prompt, []):
            while True:
                if index >= limit:
                    raise ReplayMismatch(f"episode {ep} ({env.prompt!r}): no replayed index left to match it")
                rec = run_episode(env, index, ExpertAgent(expert, episode_rng(collected["seed"], task, index)),
                                  render_every=0, labels=True)
                index += 1
                if rec.success:
                    break
            state, _ = reader.low_dim(ep)
            n = min(len(state), rec.steps)
            diff = float(np.abs(np.stack(rec.states)[:n] - state[:n]).max())
            if abs(rec.steps - len(state)) > MAX_EXTRA_STEPS or diff > STATE_ATOL:
                raise ReplayMismatch(f"episode {ep} ({env.prompt!r}, init index {index - 1}): the replay does not "
                                     f"reproduce the dataset's states ({rec.steps} steps against {len(state)}, max "
                                     f"difference {diff:.2g}): collected by other code or settings")
            last = np.minimum(np.arange(len(state)), rec.steps - 1)  # a step more or less at the end: hold the last
            columns[reader.episodes[ep].episode_index] = {LABEL_PREFIX + k: np.stack(v)[last]
                                                          for k, v in rec.labels.items()}
            bar.update(1)
        env.close()
    bar.close()
    return add_frame_columns(src, dst, columns, overwrite=overwrite)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m contextflow.sim_clients.relabel", description=__doc__.split("\n\n")[0])
    p.add_argument("src", help="a dataset contextflow-collect wrote (with meta/collect.json)")
    p.add_argument("dst", help="where the labelled copy goes")
    p.add_argument("--start-index", type=int, required=True, help="the --start-index it was collected with")
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    try:
        info = relabel(args.src, args.dst, args.start_index, overwrite=args.overwrite, progress=not args.no_progress)
    except (ReplayMismatch, FileExistsError, ValueError) as exc:
        print(f"relabel: {exc}", file=sys.stderr)
        return 2
    print(f"{args.dst}: {info['total_episodes']} episodes with "
          f"{', '.join(k for k in info['features'] if k.startswith(LABEL_PREFIX))}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
