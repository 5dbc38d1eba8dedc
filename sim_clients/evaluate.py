"""`contextflow-eval`: evaluate a served policy in a sim, one demo per task, N trials per task.

    contextflow-eval --server ws://gpu-box:8000 --sim libero --suite libero_object --tasks milk "tomato sauce" \\
        --trials 50 --seed 7 --replan 5 --video videos/ --out results/

Per task: one demonstration of that task goes to the server with `set_demo` — from --demo-from (a folder of
protocol Episode .npz files, or any dataset contextflow-train reads: LeRobot v2.x / v3.0, image or video, LIBERO
hdf5; matched by prompt), else collected by the scripted expert from an initial configuration none of the trials
uses (LIBERO: init states past the trials', then fresh seeded layouts). Trial i starts from the task's i-th initial
configuration (LIBERO's protocol: the suite's init states, 10 settle steps, max steps per suite) and runs through the
client, replanning every --replan actions; images are rendered only at replans, at the server's image size and for
its cameras. A success table is printed and written as results.md + results.json under --out; with --video, one mp4
per trial shows the demo (left) and the rollout (right) at the replan frames. --prompt replaces the task string sent
with the demo and every observation (`--prompt ""`: none, so the task can come from the demo alone, as in training
with --prompt-dropout); demos are still matched by the task's own string.

--move-target CM / --move-destination CM move the task's object / its destination that far from where each trial's
layout puts it, in a direction seeded per (--move-seed, task, trial), collision-free and settled (LIBERO;
sim_clients/displace.py); the demo still comes from an unmoved layout, so a policy that replays the demo's path
fails and one that looks at where things are does not. results.json reports each trial's move; a trial whose layout
takes no such move is reported as unplaceable and not run (nor counted). A trial whose physics diverges under the
policy's actions (ALOHA: MuJoCo's bad-acceleration error) is a failed trial, reported as such (`physics_error`).

--executor picks how chunks are executed (contextflow.client.ChunkExecutor): `sync` (default: replan every
--replan actions and wait for the answer), `async` (the next chunk is requested in the background every --replan
steps and spliced in when it arrives) or `rtc` (async with real-time chunking: the server guides the new chunk to
continue the old one). --latency-ms adds a delay to every request (a slow network). With async/rtc or a latency the
loop runs in wall-clock real time at --control-hz (default: the sim's control rate), and the table adds the action
jump at chunk switches over the jump elsewhere ("switch ratio") and the control steps lost waiting for a chunk.

--policy picks what acts, on the same trials, demos and moves: `server` (default: the served policy), or a reference
that needs no server: `expert` (the scripted expert, reading the sim's state) or `replay` (the demo's actions
replayed open loop from the trial's start, its last action held after its end). A suite the replay passes is too
easy to tell a policy that looks from one that copies.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from ..client.executor import MODES as EXECUTORS
from ..datasets import read_episodes, task_key
from ..protocol import Episode
from ..protocol.cli_help import HelpFormatter
from .calibration import declared
from .collect import episode_rng, slug
from .displace import Move, Unplaceable, add_move_args, describe_move, move_from_args, use_move
from .rollout import ExpertAgent, PolicyAgent, run_episode
from .sealed import add_sealed_arg, check as check_sealed, split_record
from .sims import SIMS, SimSpec, get_sim, select_tasks, suite_help

DEMO_LAYOUT_OFFSET = 100_000  # first episode index of the fresh layouts demos come from when none is left
DEMO_ATTEMPTS = 8
POLICIES = ("server", "expert", "replay")  # --policy: what acts in the trials
BASELINE_VIEW = ((64, 64), None)  # expert and replay: the image size the demo is recorded at, the sim's own cameras
VIDEO_SIZE = 256  # videos are for people: each camera rendered at this size, every control step


def video_name(suite: str, task: str, prompt: str, trial: int) -> str:
    """A trial's mp4 under --video (contextflow-report finds it by this name)."""
    return f"{suite}_{slug(task, 20)}_{slug(prompt, 60)}_trial{trial:03d}.mp4"


def sheet_name(suite: str, task: str) -> str:
    """A task's contact sheet under --video."""
    return f"{suite}_{slug(task, 20)}_contact_sheet.png"


def load_demos(source: str | Path) -> dict[str, Sequence[Episode]]:
    """task key (`contextflow.datasets.task_key`) -> that task's episodes, from whatever
    `contextflow.datasets.read_episodes` reads: a folder of .npz Episodes (or one file), a LeRobot dataset (v2.x or
    v3.0, PNG or video cameras) or LIBERO hdf5 — the layouts contextflow-train reads, through the same reader.
    Episodes decode when indexed (one per task is used). Raises DatasetError (a ValueError naming the path and what
    was expected) for a source it cannot read."""
    episodes = read_episodes(source)
    groups: dict[str, list[int]] = {}
    for k, prompt in enumerate(episodes.prompts):
        groups.setdefault(task_key(prompt), []).append(k)
    return {task: episodes.select(positions) for task, positions in groups.items()}


def expert_demo(spec: SimSpec, env, after: int, seed: int, task: str) -> tuple[Episode, int]:
    """A successful expert episode from an initial configuration no trial uses (trials use 0..after-1)."""
    expert = spec.make_expert(env)
    n_init = getattr(env, "num_init_states", 0) or 0
    candidates = list(range(after, n_init)) + [DEMO_LAYOUT_OFFSET + k for k in range(DEMO_ATTEMPTS)]
    for index in candidates[:DEMO_ATTEMPTS]:
        try:
            rec = run_episode(env, index, ExpertAgent(expert, episode_rng(seed, task, index)), render_every=1)
        except spec.physics_errors():  # the sim diverged: a failed attempt
            continue
        if rec.success:
            return rec.to_episode(), index
    raise RuntimeError(f"the expert failed {DEMO_ATTEMPTS} demo attempts for {env.prompt!r}")


def calibrated(demo: Episode, env) -> Episode:
    """The demo with the scene's fixed-camera calibration when it has none (a demo file recorded before episodes
    carried it, in the same scene and at the same image size); unchanged otherwise."""
    missing = {cam: p for cam, p in env.calibration().items()
               if cam not in demo.calibration and demo.images[cam].shape[1:3] == tuple(env.size_of(cam))}
    return replace(demo, calibration={**demo.calibration, **missing}, _hash=None) if missing else demo


class ReplayAgent:
    """The demo's actions in order, open loop from the trial's start (the last one held after the demo's end)."""

    def __init__(self, demo: Episode) -> None:
        self.actions, self.t = np.asarray(demo.actions, np.float32), 0

    def reset(self, env) -> None:
        self.t = 0

    def act(self, obs: dict) -> np.ndarray:
        self.t += 1
        return self.actions[min(self.t - 1, len(self.actions) - 1)]


class EvalPolicy:
    """What the executor calls: the client, with the --prompt override and the injected --latency-ms per request."""

    def __init__(self, client: Any, prompt: str | None, latency_ms: float) -> None:
        self.client, self.prompt, self.latency_s = client, prompt, latency_ms / 1000.0
        self.retarget: dict | None = None  # what the server localized at this episode's start (PROTOCOL §5.1.2)

    @property
    def metadata(self) -> dict:
        return self.client.metadata

    def infer(self, obs: dict, rtc: dict | None = None) -> np.ndarray:
        if self.prompt is not None:
            obs = {**obs, "prompt": self.prompt}
        if self.latency_s > 0:
            time.sleep(self.latency_s)
        actions = self.client.infer(obs, rtc=rtc)
        found = self.client.last_reply.get("retarget")  # a retargeting server's estimate, when it localized
        if found is not None or obs.get("episode_start"):
            self.retarget = found
        return actions


def execution_summary(rows: list[dict]) -> dict:
    """Pooled over trials: mean action jump at chunk switches / elsewhere (the switch ratio), slots lost per trial."""
    def total(key: str) -> float:
        return float(sum(r[key] for r in rows))

    switch = total("switch_jump_sum") / max(total("switches"), 1)
    other = total("other_jump_sum") / max(total("others"), 1)
    n = max(len(rows), 1)
    return {"switch_jump": switch, "other_jump": other, "switch_ratio": switch / other if other > 0 else float("nan"),
            "lost_waiting_per_trial": total("lost_waiting") / n, "lost_other_per_trial": total("lost_other") / n,
            "mean_delay_steps": float(np.mean([r["mean_delay"] for r in rows])) if rows else 0.0,
            "late_switches": int(total("late_switches")) if all("late_switches" in r for r in rows) else 0,
            "mean_latency_ms": float(np.mean([r["mean_latency_ms"] for r in rows])) if rows else 0.0}


def markdown_table(results: dict) -> str:
    pacing = results.get("control_hz")
    policy = results.get("policy", "server")
    acts = f"{results['server']} ({results['metadata'].get('preset')})" if policy == "server" else (
        "the scripted expert" if policy == "expert" else "the demo's actions replayed open loop")
    lines = [f"# {results['sim']} {results['suite']}: {acts}", "",
             f"seed {results['seed']}, replan every {results['replan']}, {results['trials']} trials per task"
             + ("" if results.get("prompt_override") is None else f", prompt sent: {results['prompt_override']!r}")
             + f", executor {results.get('executor', 'sync')}"
             + (f", {results['move']}" if results.get("move") else "")
             + (f", {results.get('latency_ms', 0):g} ms injected latency, real time at {pacing:g} Hz"
                if pacing else ""),
             ""]
    head = "| # | task | success | rate | mean steps | demo |"
    rule = "|---|---|---|---|---|---|"
    if pacing:
        head += " switch ratio | steps lost waiting / trial | steps lost to the sim / trial | delay (steps) |"
        rule += "---|---|---|---|"
    lines += [head, rule]
    for r in results["tasks"]:
        skipped = f" ({len(r['unplaceable'])} unplaceable)" if r.get("unplaceable") else ""
        skipped += f" ({r['physics_errors']} diverged)" if r.get("physics_errors") else ""
        line = (f"| {r['id']} | {r['task']} | {r['successes']}/{r['trials']}{skipped} | {r['success_rate']:.0%} | "
                f"{r['mean_steps']:.0f} | {r['demo']} |")
        if pacing:
            x = r["execution"]
            line += (f" {x['switch_ratio']:.2f} | {x['lost_waiting_per_trial']:.1f} | {x['lost_other_per_trial']:.1f} |"
                     f" {x['mean_delay_steps']:.1f} |")
        lines.append(line)
    lines.append(f"| | **mean** | {results['successes']}/{results['total_trials']} | "
                 f"**{results['success_rate']:.1%}** | | |" + (" | | | |" if pacing else ""))
    return "\n".join(lines) + "\n"


@dataclass
class EvalConfig:
    """One evaluation: contextflow-eval's flags, a field each (`video_dir` is --video; the defaults are the CLI's)."""
    server: str | None  # ws:// or grpc:// address of a contextflow-serve (None: a --policy that needs none)
    sim: str = "libero"
    suite: str | None = None  # unset: the sim's default suite
    tasks: list[str] | None = None  # indices, ids or language; unset: every task of the suite
    trials: int = 50  # per task
    seed: int = 7  # the sim layouts and the flow noise per trial step
    replan: int = 5
    demo_from: str | Path | None = None  # unset: the scripted expert records each task's demo
    video_dir: str | Path | None = None
    video_size: int = VIDEO_SIZE
    out: str | Path | None = "eval_results"  # None: results are returned, not written
    render_size: int = 256
    fast_render: bool = False
    api_key: str | None = None
    max_steps: int | None = None  # caps the trials only
    first_trial: int = 0
    progress: bool = True
    prompt: str | None = None  # sent instead of the task's own; "": none
    executor: str = "sync"
    latency_ms: float = 0.0
    control_hz: float | None = None  # unset: the sim's rate when execution is async or delayed
    rtc_jacobian: bool | None = None
    move: Move | None = None
    calib_noise: tuple[float, float] | None = None  # the demo's calibration declared off by (DEG, CM), seeded
    policy: str = "server"  # what acts: the served policy, or the expert / the demo replayed open loop (POLICIES)
    demo_task: str | None = None  # a control: every task's demo recorded by the expert on this task instead
    sealed: bool = False  # a standing measurement, declared: its trials may touch the sealed split (sealed.py)

    def __post_init__(self) -> None:
        if self.policy not in POLICIES:
            raise ValueError(f"--policy: expected one of {', '.join(POLICIES)}, got {self.policy!r}")
        if (self.policy == "server") != (self.server is not None):
            raise ValueError("--server: the served policy needs one" if self.policy == "server" else
                             f"--policy {self.policy}: acts without a server; --server is not used")
        if self.policy != "server" and (self.executor != "sync" or self.latency_ms or self.calib_noise):
            raise ValueError(f"--policy {self.policy}: --executor, --latency-ms and --calib-noise are the server's")
        if self.executor not in EXECUTORS:
            raise ValueError(f"--executor: expected one of {', '.join(EXECUTORS)}, got {self.executor!r}")
        if self.latency_ms < 0 or (self.control_hz is not None and self.control_hz <= 0):
            raise ValueError("--latency-ms must be >= 0 and --control-hz > 0")


def _grasping_arm(spec: SimSpec, actions, key: str = "arm") -> dict:
    """{key: the arm that closed its gripper on something first, by these commands (None: none did)} for a robot of
    several arms (ALOHA): did the policy use the hand its demo used? {} for a one-armed robot."""
    from ..retarget.joints import grasping_arm
    from ..robots import JointLayout, get_robot

    layout = get_robot(spec.robot_type).layout
    if not isinstance(layout, JointLayout) or len(layout.arms) < 2 or not len(actions):
        return {}
    return {key: grasping_arm(np.asarray(actions), layout)}


def _sheet_camera(env) -> str:
    """The camera a contact sheet shows: the fixed one that sees the whole scene (ALOHA's top, LIBERO's agent
    view), else the first."""
    cams = tuple(env.cameras)
    return next((c for c in ("top", "image", "agentview") if c in cams), cams[0])


def evaluate(config: EvalConfig, log: Callable[[str], None] = print) -> dict:
    """Run `config`'s trials; -> the results (as results.json holds them), also written under config.out."""
    from tqdm import tqdm

    from ..client import ContextFlowClient

    c = config
    spec = get_sim(c.sim)
    suite = spec.check_suite(c.suite)
    control_hz = c.control_hz
    if control_hz is None and (c.executor != "sync" or c.latency_ms > 0):
        control_hz = float(spec.control_hz)  # async execution only means something in real time
    split = check_sealed("contextflow-eval", c.sim, c.first_trial, c.trials, c.seed, c.sealed)
    task_ids = select_tasks(spec, suite, c.tasks)
    demos = load_demos(c.demo_from) if c.demo_from else {}
    client = ContextFlowClient(c.server, api_key=c.api_key) if c.policy == "server" else None
    meta = client.meta if client else None
    image_size, cameras = (tuple(meta.image_size), tuple(meta.cameras)) if meta else BASELINE_VIEW
    fixed_size = meta.localize_size if meta else None  # the server localizes on larger images of fixed cameras
    served = client.metadata if client else {"preset": c.policy}
    results = {"server": c.server, "policy": c.policy, "sim": c.sim, "suite": suite, "seed": c.seed,
               "replan": c.replan, "first_trial": c.first_trial, "split": split_record(split),
               "trials": c.trials, "prompt_override": c.prompt, "executor": c.executor, "latency_ms": c.latency_ms,
               "control_hz": control_hz,
               "rtc_jacobian": c.rtc_jacobian, "move": describe_move(c.move),
               "calib_noise": list(c.calib_noise) if c.calib_noise else None, "demo_task": c.demo_task,
               "rtc": "rtc" in (served.get("features") or []),
               "metadata": {k: v for k, v in served.items() if k in ("preset", "cameras", "image_size",
                                                                            "state_dim", "action_dim",
                                                                            "action_horizon")},
               "tasks": []}
    bar = tqdm(total=c.trials * len(task_ids), desc=f"eval {suite}", unit="trial", disable=not c.progress,
               dynamic_ncols=True)
    t0 = time.perf_counter()
    try:
        for number, task in enumerate(task_ids):
            env = spec.make_env(suite, task, image_size, render=True, cameras=cameras, seed=c.seed,
                                render_size=c.render_size, fast_render=c.fast_render, fixed_size=fixed_size)
            if meta and (env.state_dim, env.action_dim) != (meta.state_dim, meta.action_dim):
                raise ValueError(f"the served model has state/action dims {meta.state_dim}/{meta.action_dim}; "
                                 f"{c.sim} has {env.state_dim}/{env.action_dim}")
            matches = demos.get(task_key(env.prompt), [])
            if c.demo_task is not None:  # a control: another task's demo (another hand, another object)
                other = spec.make_env(suite, c.demo_task, image_size, render=True, cameras=cameras, seed=c.seed,
                                      render_size=c.render_size, fast_render=c.fast_render, fixed_size=fixed_size)
                demo, index = expert_demo(spec, other, c.first_trial + c.trials, c.seed, c.demo_task)
                demo, demo_source = calibrated(demo, other), f"control: {c.demo_task}'s expert, episode {index}"
                other.close()
            elif matches:
                demo, demo_source = matches[0], f"from {Path(c.demo_from).name}"
            else:
                if c.demo_from:
                    log(f"no demo for {env.prompt!r} in {c.demo_from}: collecting one with the expert")
                demo, index = expert_demo(spec, env, c.first_trial + c.trials, c.seed, task)
                demo_source = f"expert, episode {index}"
            if c.prompt is not None:
                demo = replace(demo, prompt=c.prompt, _hash=None)
            demo = calibrated(demo, env)
            if c.calib_noise:  # the images stay the true camera's: only what the robot declares is off
                demo = replace(demo, calibration=declared(demo.calibration, c.calib_noise, c.seed, task), _hash=None)
            if client:
                client.set_demo(demo)
            use_move(env, c.move, c.sim)  # the trials' layouts only: the demo above came from an unmoved one
            if c.max_steps:  # caps the trials only: a demo the expert collects above ran to the suite's limit
                env.max_steps = int(c.max_steps)
            current = {"trial": 0}

            def seed_for(t, _task=zlib.crc32(task.encode())):  # reproducible flow noise per (seed, task, trial, step)
                key = np.random.SeedSequence([c.seed, _task, current["trial"], t])
                return int(key.generate_state(1)[0] % 2**31)

            policy = EvalPolicy(client, c.prompt, c.latency_ms) if client else None
            agent = PolicyAgent(policy, replan_every=c.replan, mode=c.executor, realtime_hz=control_hz,
                                seed_for=seed_for, rtc_jacobian=c.rtc_jacobian) if client else ReplayAgent(demo)
            expert = spec.make_expert(env) if c.policy == "expert" else None
            trial_rows, unplaced, sheet_rows = [], [], []
            for trial in range(c.first_trial, c.first_trial + c.trials):
                current["trial"] = trial
                started = time.perf_counter()
                if expert is not None:  # its noise seeded per (seed, task, trial), as a collected episode's
                    agent = ExpertAgent(expert, episode_rng(c.seed, task, trial))
                stats = agent.episode_stats if client else dict
                try:
                    rec = run_episode(env, trial, agent, render_every=c.replan, keep_images=False,
                                      film=c.video_size if c.video_dir is not None else 0)
                except Unplaceable as exc:  # --move-*: this layout takes no such move; reported, not run
                    unplaced.append({"episode": trial, "unplaceable": str(exc)})
                    bar.update(1)
                    continue
                except spec.physics_errors() as exc:  # the sim diverged under the policy's actions: a failed trial
                    trial_rows.append({"episode": trial, "success": False, "steps": env.steps,
                                       "seconds": round(time.perf_counter() - started, 2), **stats(),
                                       "physics_error": str(exc)})
                    bar.update(1)
                    continue
                trial_rows.append({"episode": trial, "success": rec.success, "steps": rec.steps,
                                   "seconds": round(rec.seconds, 2), **stats(), **_grasping_arm(spec, rec.actions),
                                   **({"moved": env.moved.as_dict()} if getattr(env, "moved", None) else {}),
                                   **({"retarget": policy.retarget} if policy and policy.retarget else {})})
                if c.video_dir is not None:
                    from .video import moments, side_by_side, write_mp4

                    frames = side_by_side(demo, rec.film, list(range(rec.steps)), tuple(env.cameras),
                                          (c.video_size, c.video_size), rec.success)
                    write_mp4(Path(c.video_dir) / video_name(suite, task, env.prompt, trial), frames,
                              fps=spec.control_hz)
                    sheet_rows.append((f"trial {trial}", moments(rec.film, _sheet_camera(env)), rec.success))
                bar.update(1)
                wins = sum(r["success"] for r in trial_rows)
                bar.set_postfix(task=number, success=f"{wins}/{len(trial_rows)}")
            if sheet_rows:
                from .video import contact_sheet

                contact_sheet(sheet_rows, Path(c.video_dir) / sheet_name(suite, task))
            wins, run = sum(r["success"] for r in trial_rows), len(trial_rows)
            diverged = sum("physics_error" in r for r in trial_rows)
            results["tasks"].append({"id": task, "task": env.prompt, "trials": run, "successes": wins,
                                     "physics_errors": diverged,
                                     "success_rate": wins / max(run, 1),
                                     "mean_steps": float(np.mean([r["steps"] for r in trial_rows])) if run else 0.0,
                                     "demo": demo_source, **_grasping_arm(spec, demo.actions, "demo_arm"),
                                     "execution": execution_summary(trial_rows) if client else None,
                                     "episodes": trial_rows, "unplaceable": unplaced})
            if client:
                agent.close()
            env.close()
    finally:
        bar.close()
        if client:
            client.close()
    total = sum(r["trials"] for r in results["tasks"])
    wins = sum(r["successes"] for r in results["tasks"])
    results.update(total_trials=total, successes=wins, success_rate=wins / max(total, 1),
                   seconds=round(time.perf_counter() - t0, 1))
    table = markdown_table(results)
    log(table)
    if c.out is not None:
        out = Path(c.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "results.md").write_text(table)
        (out / "results.json").write_text(json.dumps(results, indent=2))
        log(f"wrote {out / 'results.md'} and {out / 'results.json'}")
    return results


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="contextflow-eval", description=__doc__.splitlines()[0],
                                formatter_class=HelpFormatter, epilog=__doc__)
    p.add_argument("--server", help="ws://host:port of a contextflow-serve (--policy server)")
    p.add_argument("--policy", choices=POLICIES, default="server", help="what acts: the served policy, the scripted "
                   "expert or the demo's actions replayed open loop (expert and replay need no server)")
    p.add_argument("--api-key", help="token for a server started with --auth-token")
    p.add_argument("--sim", choices=sorted(SIMS), default="libero", help="simulator")
    p.add_argument("--suite", help=suite_help())
    p.add_argument("--tasks", nargs="*", help="task indices, ids or language (default: every task of the suite)")
    p.add_argument("--trials", type=int, default=50, help="trials per task")
    p.add_argument("--first-trial", type=int, default=0, help="initial configuration of the first trial")
    p.add_argument("--demo-from", help="demos to take, matched by task string: a folder of Episode .npz files or a "
                   "dataset contextflow-train reads (LeRobot v2.x/v3.0, LIBERO hdf5); unset: the expert records one")
    p.add_argument("--video", help="write one side-by-side mp4 per trial here: the demo left, the trial right, "
                   "every control step, rendered at --video-size")
    p.add_argument("--video-size", type=int, default=VIDEO_SIZE, help="the videos' camera tiles, in pixels")
    p.add_argument("--out", default="eval_results", help="folder for results.md and results.json")
    p.add_argument("--seed", type=int, default=7, help="seeds the sim layouts and the flow noise per trial step")
    p.add_argument("--replan", type=int, default=5, help="actions executed per inference (async/rtc: steps between "
                   "requests, or back to back when a round trip is longer)")
    p.add_argument("--executor", choices=EXECUTORS, default="sync",
                   help="sync: wait for each chunk; async: request the next in the background; rtc: async with "
                   "real-time chunking (falls back to async if the server lacks it)")
    p.add_argument("--latency-ms", type=float, default=0.0, help="extra delay injected into every request")
    p.add_argument("--rtc-no-jacobian", action="store_const", const=False, dest="rtc_jacobian",
                   help="rtc: Jacobian-free guidance (correction = error; cheaper on the server: docs/RTC.md)")
    p.add_argument("--control-hz", type=float, help="run in wall-clock real time at this rate (default: the sim's "
                   "control rate with --executor async/rtc or --latency-ms; else as fast as possible)")
    p.add_argument("--max-steps", type=int, help="cap each trial at this many steps (unset: the suite's limit; "
                   "demos the expert collects keep the suite's limit)")
    p.add_argument("--render-size", type=int, default=256, help="square render size before resizing to the model's")
    p.add_argument("--fast-render", action="store_true", help="LIBERO: no table reflection (faster; docs/EXPERTS.md)")
    p.add_argument("--prompt", help="task string sent with the demo and every observation instead of the task's own "
                   "('' = none: the demo alone tells the task); default: the task's")
    add_move_args(p, "the trials' layouts (the demo's stays unmoved)")
    p.add_argument("--calib-noise", type=float, nargs=2, metavar=("DEG", "CM"), help="declare the demo's camera "
                   "calibration off by DEG degrees and CM cm (one consistent error per task, seeded by --seed; the "
                   "images stay the true camera's): what a lab's calibration error costs the retargeting")
    p.add_argument("--demo-task", help="a control: every trial gets the demo the expert records on this task (id as "
                   "--tasks takes it) instead of its own: the other hand's, another object's; does the policy follow "
                   "the demo or the task?")
    add_sealed_arg(p)
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.trials < 1 or args.replan < 1 or args.first_trial < 0:
        print("contextflow-eval: --trials and --replan must be >= 1, --first-trial >= 0", file=sys.stderr)
        return 2
    try:
        evaluate(EvalConfig(args.server, args.sim, args.suite, args.tasks, args.trials, seed=args.seed,
                            replan=args.replan, demo_from=args.demo_from, video_dir=args.video,
                            video_size=args.video_size, out=args.out, render_size=args.render_size,
                            fast_render=args.fast_render, api_key=args.api_key, max_steps=args.max_steps,
                            first_trial=args.first_trial, prompt=args.prompt, progress=not args.no_progress,
                            executor=args.executor, latency_ms=args.latency_ms, control_hz=args.control_hz,
                            rtc_jacobian=args.rtc_jacobian, move=move_from_args(args, args.seed),
                            calib_noise=tuple(args.calib_noise) if args.calib_noise else None, policy=args.policy,
                            demo_task=args.demo_task, sealed=args.sealed))
    except (ValueError, FileNotFoundError) as exc:
        print(f"contextflow-eval: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
