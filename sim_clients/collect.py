"""`contextflow-collect`: run a scripted expert in a sim and write its successful episodes as a LeRobotDataset.

    contextflow-collect --sim libero --suite libero_object --episodes 50 --out data/libero_object --image-size 64
    contextflow-collect --sim libero --suite libero_spatial --tasks 0 "next to the plate" --episodes 5 \\
        --out data/spatial --npz demos/spatial

Episode k of a task starts from the task's k-th initial configuration (LIBERO: the suite's init states, fresh
seeded layouts past the last one) with expert noise seeded by (--seed, task, k). Failed episodes are dropped and
counted (`--fill` keeps trying new episodes until each task has --episodes successes, at most twice as many tries).
Images are rendered every step at --render-size and resized to --image-size (the model's size); --video stores
them as H.264 video instead of PNG. --labels also records what the simulator knows and the cameras do not, for
training-only supervision (LIBERO: the target object's and the destination's positions relative to the hand, and
per camera the role of every pixel: background, robot, target, destination, other object) as `label.*` columns.
--move-target LO:HI / --move-destination LO:HI move the task's object / destination by a distance drawn per episode
from that range (cm), in a seeded direction (sim_clients/displace.py), so a demo and a training episode of one task
differ by more than LIBERO's 1-2 cm.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import time
import zlib
from pathlib import Path

import numpy as np

from ..datasets import LABEL_PREFIX, LAYOUTS, LeRobotWriter
from ..protocol.cli_help import HelpFormatter
from .displace import Move, Unplaceable, add_move_args, describe_move, move_from_args, use_move
from .rollout import ExpertAgent, run_episode
from .sims import SIMS, get_sim, select_tasks, suite_help


def slug(text: str, limit: int = 80) -> str:
    return re.sub(r"[^a-z0-9]+", "_", text.lower()).strip("_")[:limit] or "task"


def episode_rng(seed: int, task: str, episode_index: int) -> np.random.Generator:
    """The expert's noise for one episode: fixed by (seed, task id, episode), whatever else is collected."""
    return np.random.default_rng([int(seed), zlib.crc32(str(task).encode()), int(episode_index)])


def collect(sim: str, suite: str | None, tasks: list[str] | None, episodes: int, out: str | Path | None,
            image_size: tuple[int, int] = (224, 224), render_size: int = 256, seed: int = 0,
            npz_dir: str | Path | None = None, start_index: int = 0, fill: bool = False, overwrite: bool = False,
            fast_render: bool = False, video: bool = False, labels: bool = False, move: Move | None = None,
            cameras: tuple[str, ...] | None = None, progress: bool = True, log=print) -> dict:
    """Collect; returns a summary dict (also written as `meta/collect.json` beside the dataset)."""
    from tqdm import tqdm

    spec = get_sim(sim)
    suite = spec.check_suite(suite)
    task_ids = select_tasks(spec, suite, tasks)
    if out is None and npz_dir is None:
        raise ValueError("nothing to write: give --out DATASET and/or --npz DIR")
    writer: LeRobotWriter | None = None
    npz_path = Path(npz_dir) if npz_dir else None
    if npz_path:
        npz_path.mkdir(parents=True, exist_ok=True)
    summary: dict = {"sim": sim, "suite": suite, "seed": seed, "image_size": list(image_size),
                     "render_size": render_size, "fast_render": fast_render, "labels": labels,
                     "cameras": list(cameras) if cameras else None,
                     "move": describe_move(move), "tasks": []}
    total_steps, t0 = 0, time.perf_counter()
    bar = tqdm(total=episodes * len(task_ids), desc=f"collect {suite}", unit="ep", disable=not progress,
               dynamic_ncols=True)
    try:
        for number, task in enumerate(task_ids):
            env = spec.make_env(suite, task, image_size, render=True, cameras=cameras, seed=seed,
                                render_size=render_size, fast_render=fast_render)
            # datasets key tasks by their prompt: two tasks with one prompt (LIBERO-90 has such pairs, in
            # different scenes) would train as one, each scene's demos conditioning the other's frames
            clash = next((t["id"] for t in summary["tasks"] if t["task"] == env.prompt), None)
            if clash is not None:
                env.close()
                raise ValueError(f"--tasks: {suite} tasks {clash} and {task} share the prompt {env.prompt!r}; a "
                                 "dataset keys tasks by prompt, so collect them into different datasets")
            use_move(env, move, sim)
            expert = spec.make_expert(env)
            kept = failed = 0
            lengths = []
            index = start_index
            limit = start_index + (2 * episodes if fill else episodes)
            while index < limit and kept < episodes:
                try:
                    rec = run_episode(env, index, ExpertAgent(expert, episode_rng(seed, task, index)),
                                      render_every=1, labels=labels)
                except Unplaceable as exc:  # --move-*: no placement fits this layout; counts as a failed episode
                    log(f"episode {index}: {exc}")
                    failed += 1
                    index += 1
                    bar.update(1)
                    continue
                total_steps += rec.steps
                if rec.success:
                    ep = rec.to_episode()
                    if out is not None:
                        if writer is None:
                            layout = LAYOUTS[spec.layout]
                            writer = LeRobotWriter(out, fps=spec.fps, cameras=tuple(env.cameras),
                                                   robot_type=spec.robot_type, overwrite=overwrite,
                                                   video=video, **layout,
                                                   names={layout["state_key"]: env.state_names,
                                                          layout["actions_key"]: env.action_names})
                        writer.add_episode(ep, task=env.prompt,
                                           extras={LABEL_PREFIX + k: np.stack(v) for k, v in rec.labels.items()})
                    if npz_path:
                        ep.save(npz_path / f"{slug(env.prompt)}_{index:04d}.npz")
                    kept += 1
                    lengths.append(rec.steps)
                else:
                    failed += 1
                index += 1
                bar.update(1)
                bar.set_postfix(task=number, kept=kept, failed=failed,
                                steps_per_s=f"{total_steps / (time.perf_counter() - t0):.1f}")
            summary["tasks"].append({"task": env.prompt, "id": task, "kept": kept, "failed": failed,
                                     "mean_length": float(np.mean(lengths)) if lengths else None})
            env.close()
    finally:
        bar.close()
        if writer is not None and writer.episodes:
            writer.close()
    seconds = time.perf_counter() - t0
    summary.update(kept=sum(t["kept"] for t in summary["tasks"]), failed=sum(t["failed"] for t in summary["tasks"]),
                   steps=total_steps, seconds=round(seconds, 1),
                   steps_per_second=round(total_steps / max(seconds, 1e-9), 2))
    if writer is not None:
        (Path(out) / "meta" / "collect.json").write_text(json.dumps(summary, indent=2))
    log(f"kept {summary['kept']} episodes, dropped {summary['failed']} failed; {total_steps} steps in "
        f"{seconds:.0f} s ({summary['steps_per_second']} steps/s)" + (f" -> {out}" if writer else ""))
    if summary["kept"] == 0:
        log("no episode succeeded: nothing was written")
    return summary


def _size(text: str) -> tuple[int, int]:
    parts = [int(p) for p in text.lower().replace("x", ",").split(",") if p]
    if len(parts) == 1:
        return parts[0], parts[0]
    if len(parts) == 2:
        return parts[0], parts[1]
    raise argparse.ArgumentTypeError(f"expected N or HxW, got {text!r}")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="contextflow-collect", description=__doc__.splitlines()[0],
                                formatter_class=HelpFormatter, epilog=__doc__)
    p.add_argument("--sim", choices=sorted(SIMS), default="libero", help="simulator")
    p.add_argument("--suite", help=suite_help())
    p.add_argument("--tasks", nargs="*", help="task indices, ids or language (default: every task of the suite)")
    p.add_argument("--episodes", type=int, required=True, help="episodes per task")
    p.add_argument("--out", help="the LeRobotDataset folder to write (must be empty unless --overwrite)")
    p.add_argument("--npz", help="also write each episode as a protocol Episode .npz here (eval demos)")
    p.add_argument("--image-size", type=_size, default=(224, 224), help="N or HxW: the model's image size")
    p.add_argument("--render-size", type=int, default=256, help="square render size before resizing")
    p.add_argument("--cameras", nargs="+", help="the cameras to record, in order (unset: the sim's default: LIBERO "
                   "both, ALOHA top; ALOHA has top, left_wrist, right_wrist, angle)")
    p.add_argument("--fast-render", action="store_true", help="LIBERO: no table reflection (faster; docs/EXPERTS.md)")
    p.add_argument("--seed", type=int, default=0, help="seeds the expert's noise per (task, episode)")
    p.add_argument("--start-index", type=int, default=0, help="first episode (init state) index per task")
    p.add_argument("--fill", action="store_true", help="retry new episodes until --episodes successes per task")
    p.add_argument("--overwrite", action="store_true", help="replace a non-empty --out")
    p.add_argument("--video", action="store_true", help="cameras as H.264 video (~20x smaller than PNG in parquet)")
    p.add_argument("--labels", action="store_true", help="also record simulator labels (label.* columns; LIBERO)")
    add_move_args(p, "every episode")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.episodes < 1:
        print("--episodes: expected >= 1", file=sys.stderr)
        return 2
    try:
        summary = collect(args.sim, args.suite, args.tasks, args.episodes, args.out, image_size=args.image_size,
                          render_size=args.render_size, seed=args.seed, npz_dir=args.npz,
                          start_index=args.start_index, fill=args.fill, overwrite=args.overwrite,
                          fast_render=args.fast_render, video=args.video, labels=args.labels,
                          move=move_from_args(args, args.seed), cameras=tuple(args.cameras) if args.cameras else None,
                          progress=not args.no_progress)
    except (ValueError, FileExistsError, NotImplementedError) as exc:
        print(f"contextflow-collect: {exc}", file=sys.stderr)
        return 2
    return 0 if summary["kept"] > 0 else 1


if __name__ == "__main__":
    sys.exit(main())
