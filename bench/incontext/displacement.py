"""Success against how far the task's object moved from where the demo had it: the benchmark that separates a policy
that looks from one that replays (LIBERO's own layouts move objects 1-2 cm).

    python -m bench.incontext.displacement --out runs/disp --distances 0 5 10 15 --trials 20 \\
        --methods expert prior oracle model --ckpt checkpoints/default
    python -m bench.incontext.displacement --out runs/disp --move destination --distances 10 --methods prior oracle

Per task one demo is recorded by the scripted expert from init state 45 or the next it solves (unmoved; kept under
OUT/demos and reused), then each method runs trials from init states 0..N-1 (`--first-trial F`: F..F+N-1) with the
object (`--move target`), the destination or both moved by each distance (contextflow-eval's move: seeded direction per trial, collision-free, settled):

- `expert`: the scripted expert, reading the sim's state (the ceiling);
- `prior`: the `demo_track` action prior alone, no model (what `correction_scale` 0 serves; model/prior.py);
- `oracle`: the same prior on the demo's path retargeted by the sim's true displacement of the object and of the
  destination since the demo (model/retarget.py), aligned with a dwell (--dwell-cm) and tracked at the OSC's pace
  (robots/libero.py LAYOUT.step_m): the ceiling of retargeting with a perfect localizer;
- `localized`: the same prior, retargeted as a `--retarget localize` server does it (server/retargeting.py): the
  displacement retarget/localize.py reads off the first observation's first camera (the demo's first frame matched
  against it through the camera's calibration), used, or the demo replayed, as its status and sampling.json's
  defaults say: no sim state;
- `model`: the checkpoint through contextflow-serve and contextflow-eval (--ckpt), served with --serve-flags
  (`--retarget localize`: the server retargets the demo by what it localizes, the `localized` method served).

`--swap-demos` is the control: each task is shown the other held-out task's demo of its suite, so a method that
goes to the demo's object fails it. Writes OUT/displacement.json (every trial, with its move) and OUT/displacement.md; `--plot PNG` draws success
against distance with Wilson intervals, one line per method.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import numpy as np
from tqdm import tqdm

from bench.incontext.plot_sessions import wilson
from bench.incontext.replay_baseline import HELD_OUT, AlignAgent
from bench.incontext.swap_demos import PAIRS
from contextflow.datasets import task_key
from contextflow.protocol import Episode
from contextflow.robots.libero import LAYOUT as LIBERO
from contextflow.server.launch import start_server, stop_server
from contextflow.sim_clients.collect import episode_rng
from contextflow.sim_clients.displace import Move, Unplaceable
from contextflow.sim_clients.evaluate import EvalConfig, evaluate, expert_demo
from contextflow.sim_clients.rollout import ExpertAgent, run_episode
from contextflow.sim_clients.sealed import add_sealed_arg, sealed_or_exit, split_record
from contextflow.sim_clients.sims import get_sim

METHODS = ("expert", "prior", "oracle", "localized", "model")
LABELS = {"expert": "scripted expert", "prior": "the demo replayed (the prior alone)",
          "oracle": "retargeted by the true displacement", "localized": "retargeted by the localizer, in-process",
          "model": "checkpoint served, replaying", "model --retarget localize": "checkpoint served, retargeting",
          "model --retarget localize --correction-scale 0": "served, retargeting, no correction"}
DEMO_INDEX = 45  # the demos' init state: no trial (0-19) uses it
IMAGE_SIZE, RENDER_SIZE = 64, 128  # bench/incontext/run.sh's collection and evaluation


def object_positions(env) -> dict[str, list[float]]:
    """Where the task's object and destination are now (the sim's truth: what the oracle reads)."""
    target, destination = env.target_and_destination()
    return {"target": env.body_pose(target)[0].tolist(), "destination": env.body_pose(destination)[0].tolist()}


def record_demos(folder: Path, tasks, seed: int) -> dict[str, tuple[Episode, dict]]:
    """task key -> (the expert's demo from init state DEMO_INDEX, its objects' positions at the start); saved as
    SUITE/TASK.npz + .json and reused, so every method and run sees the same demo."""
    spec, out = get_sim("libero"), {}
    for suite, task in tasks:
        env = spec.make_env(suite, task, (IMAGE_SIZE, IMAGE_SIZE), render=True, render_size=RENDER_SIZE,
                            fast_render=True)
        npz = folder / suite / f"{task_key(env.prompt).replace(' ', '_')}.npz"
        if not npz.exists():
            npz.parent.mkdir(parents=True, exist_ok=True)
            # the first init state from DEMO_INDEX on that the expert solves (LIBERO-10's weaker experts miss some)
            demo, index = expert_demo(spec, env, DEMO_INDEX, seed, task)
            env.reset(index)
            demo.save(npz)
            npz.with_suffix(".json").write_text(json.dumps({**object_positions(env), "init_state": index}))
        out[task_key(env.prompt)] = (Episode.load(npz), json.loads(npz.with_suffix(".json").read_text()))
        env.close()
    return out


class OracleAgent(AlignAgent):
    """The demo_track prior on the demo's path retargeted by the sim's true displacement of the object and the
    destination since the demo (read at every reset), moved as a server moves a session's path (model/retarget.py)."""

    def __init__(self, demo: Episode, demo_positions: dict, replan: int, dwell_m: float) -> None:
        import torch

        from contextflow.model import DemoCache

        # tracked at the OSC's real pace: the way back onto a path 10 cm away is not the 1-2 cm the served prior
        # (HAND_ACTION_M) was tuned on
        super().__init__(demo, replan, track=True, dwell_m=dwell_m, hand_m=LIBERO.step_m)
        self.demo, self.demo_positions = demo, demo_positions
        # the demo as a session holds it, with no model: its path alone, no encoding
        self.cache = DemoCache("block_causal", torch.zeros((1, 0), dtype=torch.long),
                               torch.zeros((1, 0), dtype=torch.bool), path=self.path)

    def reset(self, env) -> None:
        from contextflow.model.retarget import retargeted

        super().reset(env)
        now = object_positions(env)
        d = {role: np.subtract(now[role], self.demo_positions[role]) for role in now}
        self.path = retargeted(self.cache, d["target"], d["destination"], self.stats, LIBERO).path


class LocalizedAgent(OracleAgent):
    """What a `--retarget localize` server does with the episode (server/retargeting.py, with sampling.json's
    defaults as checkpoints/default serves them): the demo's view of its calibrated camera, the first observation
    localized against it, and the path moved, replayed or refused as the estimate's status says. No sim state."""

    def reset(self, env) -> None:
        from contextflow.model.sampling import SamplingConfig
        from contextflow.server import retargeting

        AlignAgent.reset(self, env)
        self.path = self.cache.path  # the demo's own, until the first observation is localized
        # the server's side of it: a policy of this robot's layout and identity stats (the path is in robot units)
        self.served = SimpleNamespace(sampling=SamplingConfig(retarget="localize"), norm_stats=self.stats,
                                      config=SimpleNamespace(cameras=env.cameras, robot=LIBERO))
        self.view = retargeting.demo_view(self.served, replace(self.demo, calibration=env.calibration(), _hash=None))
        self.estimate: dict | None = None
        self.localized = False

    def needs_images(self) -> bool:
        return not self.localized

    def act(self, obs: dict) -> np.ndarray:
        from contextflow.server import retargeting

        if not self.localized:  # the episode's first observation (without a view: the demo's own path, as served)
            self.localized = True
            if self.view is not None:
                found = retargeting.localize(self.served, "", self.cache, self.view, obs["images"])
                if found.cache is None:
                    raise retargeting.refusal(found.estimate)
                self.path, self.estimate = found.cache.path, found.estimate
        return super().act(obs)


def run_local(method: str, demos, tasks, move: Move | None, trials: range, replan: int, dwell_m: float,
              bar) -> list[dict]:
    spec, rows = get_sim("libero"), []
    for suite, task in tasks:
        env = spec.make_env(suite, task, (IMAGE_SIZE, IMAGE_SIZE), render=method == "localized",
                            render_size=RENDER_SIZE, fast_render=True)
        demo, positions = demos[task_key(env.prompt)]
        env.move = move
        if method == "expert":
            expert = spec.make_expert(env)
        agents = {"oracle": OracleAgent, "localized": LocalizedAgent}
        agent = (agents[method](demo, positions, replan, dwell_m) if method in agents
                 else AlignAgent(demo, replan, track=True) if method == "prior" else None)
        episodes, unplaced = [], []
        for trial in trials:
            if method == "expert":
                agent = ExpertAgent(expert, episode_rng(0, task, trial))
            try:
                rec = run_episode(env, trial, agent, render_every=0, keep_images=False)
            except Unplaceable as exc:
                unplaced.append({"episode": trial, "unplaceable": str(exc)})
                bar.update(1)
                continue
            episodes.append({"episode": trial, "success": bool(rec.success), "steps": rec.steps,
                             **({"moved": env.moved.as_dict()} if env.moved else {}),
                             **({"estimate": agent.estimate} if method == "localized" else {})})
            bar.update(1)
        rows.append({"suite": suite, "task": task, "prompt": env.prompt, "episodes": episodes,
                     "unplaceable": unplaced})
        env.close()
    return rows


def write_demos(folder: Path, demos: dict[str, tuple[Episode, dict]], tasks) -> Path:
    """The demos as contextflow-eval --demo-from reads them (SUITE/*.npz, keyed by prompt): each under the prompt of
    the task it is shown to, so a swapped demo reaches the other task."""
    spec = get_sim("libero")
    for suite, task in tasks:
        env = spec.make_env(suite, task, (IMAGE_SIZE, IMAGE_SIZE), render=False)
        demo = replace(demos[task_key(env.prompt)][0], prompt=env.prompt, _hash=None)
        env.close()
        (folder / suite).mkdir(parents=True, exist_ok=True)
        demo.save(folder / suite / f"{task_key(env.prompt).replace(' ', '_')}.npz")
    return folder


def run_model(ckpt: str, demos_dir: Path, tasks, move: Move | None, trials: range, seed: int, replan: int,
              bar, serve_flags: tuple[str, ...] = (), sealed: bool = False) -> list[dict]:
    proc, url = start_server(["--ckpt", str(ckpt), "--torch-threads", "1", *serve_flags], timeout=300, echo=False)
    rows = []
    try:
        for suite in dict.fromkeys(s for s, _ in tasks):
            ids = [t for s, t in tasks if s == suite]
            config = EvalConfig(url, "libero", suite, ids, len(trials), seed=seed, replan=replan,
                                first_trial=trials.start,
                                demo_from=demos_dir / suite, out=None, render_size=RENDER_SIZE, fast_render=True,
                                progress=False, move=move, sealed=sealed)
            res = evaluate(config, log=lambda *_: None)
            for r in res["tasks"]:
                rows.append({"suite": suite, "task": r["id"], "prompt": r["task"], "episodes": r["episodes"],
                             "unplaceable": r["unplaceable"]})
            bar.update(len(trials) * len(ids))
    finally:
        stop_server(proc)
    return rows


def load_points(path: Path) -> list[dict]:
    return json.loads(path.read_text())["points"] if path.exists() else []


def table(points: list[dict]) -> str:
    lines = ["| moved | distance (cm) | method | success | rate (95% Wilson) | per task |", "|---|---|---|---|---|---|"]
    for p in points:
        wins = [sum(e["success"] for e in r["episodes"]) for r in p["rows"]]
        n = sum(len(r["episodes"]) for r in p["rows"])
        rate, lo, hi = wilson(sum(wins), n)
        per = ", ".join(f"{r['prompt'].split(' and ')[0].removeprefix('pick up the ')} {w}/{len(r['episodes'])}"
                        for r, w in zip(p["rows"], wins))
        lines.append(f"| {p['moved']} | {p['distance_cm']:g} | {p['method']} | {sum(wins)}/{n} | "
                     f"{rate:.1f}% ({lo:.1f}-{hi:.1f}) | {per} |")
    return "\n".join(lines) + "\n"


def plot(points: list[dict], png: Path, moved: str) -> None:
    """Success against distance for the points where `moved` moved, one line per method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    points = [p for p in points if p["moved"] == moved]
    fig, ax = plt.subplots(figsize=(10, 4.2), dpi=150)
    for method in dict.fromkeys(p["method"] for p in points):
        sel = sorted((p for p in points if p["method"] == method), key=lambda p: p["distance_cm"])
        xs, ys, los, his = [], [], [], []
        for p in sel:
            eps = [e for r in p["rows"] for e in r["episodes"]]
            rate, lo, hi = wilson(sum(e["success"] for e in eps), len(eps))
            xs.append(p["distance_cm"]), ys.append(rate), los.append(rate - lo), his.append(hi - rate)
        label = LABELS.get(method.split("+")[0], method) + (" + swapped demo" if "+swapped" in method else "")
        ax.errorbar(xs, ys, yerr=[los, his], marker="o", capsize=3, label=f"{label} ({sel[-1]['trials']}/task)")
    ax.set(xlabel=f"{moved} moved from where the demo had it (cm)", ylabel="success (%)",
           ylim=(-3, 103), title="Held-out LIBERO tasks: success against displacement")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1), fontsize=8)
    fig.tight_layout()
    fig.savefig(png)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0], formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=__doc__)
    p.add_argument("--out", type=Path, required=True, help="folder: demos/, displacement.json, displacement.md")
    p.add_argument("--distances", type=float, nargs="+", default=[0, 5, 10, 15], help="cm")
    p.add_argument("--move", choices=("target", "destination", "both"), default="target")
    p.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS))
    p.add_argument("--ckpt", default="checkpoints/default", help="the model method's checkpoint")
    p.add_argument("--trials", type=int, default=20, help="per task: init states F..F+N-1")
    p.add_argument("--first-trial", type=int, default=0, help="F: the first init state (20: states nobody tuned on)")
    p.add_argument("--seed", type=int, default=7, help="seeds the demos' expert, the moves and the flow noise")
    p.add_argument("--replan", type=int, default=5)
    p.add_argument("--tasks", nargs="+", help="SUITE:TASK pairs (default: the paper's four held-out tasks)")
    p.add_argument("--dwell-cm", type=float, default=0.5, help="oracle: model/prior.py align's dwell_m, in cm")
    p.add_argument("--swap-demos", action="store_true", help="the control: each held-out task shown its suite's "
                   "other held-out task's demo (swap_demos.py's pairs); success must fall (points '+swapped demo')")
    p.add_argument("--serve-flags", default="", help="model: contextflow-serve flags, e.g. '--retarget localize "
                   "--correction-scale 0' (the point is named 'model' plus them)")
    p.add_argument("--report", action="store_true", help="run nothing: the table (and --plot) from OUT's results")
    p.add_argument("--plot", type=Path, help="also draw the curve here")
    add_sealed_arg(p)
    args = p.parse_args(argv)
    split = "open" if args.report else sealed_or_exit("bench.incontext.displacement", args.first_trial, args.trials,
                                                       args.seed, args.sealed)
    tasks = [tuple(t.split(":")) for t in args.tasks] if args.tasks else list(HELD_OUT)
    demos = {} if args.report else record_demos(args.out / "demos", tasks, args.seed)
    if args.swap_demos:  # each held-out task gets its suite's other held-out task's demo (its own prompt kept)
        for a, b in PAIRS.values():
            if task_key(a) in demos and task_key(b) in demos:
                demos[task_key(a)], demos[task_key(b)] = demos[task_key(b)], demos[task_key(a)]
    trials = range(args.first_trial, args.first_trial + args.trials)
    result_path = args.out / "displacement.json"
    todo = [] if args.report else [(d, m) for d in args.distances for m in args.methods]
    bar = tqdm(total=len(todo) * len(tasks) * args.trials, desc="displacement", unit="trial", dynamic_ncols=True,
               disable=args.report)
    t0 = time.perf_counter()
    for dist, method in todo:
        cm = (dist, dist)
        move = None if dist == 0 else Move(target_cm=cm if args.move in ("target", "both") else (0.0, 0.0),
                                           destination_cm=cm if args.move in ("destination", "both") else (0.0, 0.0),
                                           seed=args.seed)
        bar.set_postfix(distance=dist, method=method)
        if method == "model":
            folder = write_demos(args.out / "demos_swapped", demos, tasks) if args.swap_demos else args.out / "demos"
            rows = run_model(args.ckpt, folder, tasks, move, trials, args.seed, args.replan, bar,
                             tuple(args.serve_flags.split()), split == "sealed")
            method = " ".join(["model", *args.serve_flags.split()])
        else:
            rows = run_local(method, demos, tasks, move, trials, args.replan, args.dwell_cm / 100, bar)
        method = method + "+swapped demo" if args.swap_demos else method
        key = (args.move, dist, method)
        points = [q for q in load_points(result_path) if (q["moved"], q["distance_cm"], q["method"]) != key]
        points.append({"moved": args.move, "distance_cm": dist, "method": method, "trials": args.trials,
                       **({"first_trial": args.first_trial} if args.first_trial else {}),
                       "seed": args.seed, "split": split_record(split),
                       **({"ckpt": args.ckpt} if method.startswith("model") else {}),
                       "rows": rows})
        result_path.write_text(json.dumps({"points": points}, indent=1))  # re-read first: runs may share OUT
    bar.close()
    points = load_points(result_path)
    points.sort(key=lambda q: (q["moved"], q["distance_cm"], METHODS.index(q["method"].split("+")[0].split()[0]), q["method"]))
    (args.out / "displacement.md").write_text(table(points))
    print(table(points))
    print(f"{time.perf_counter() - t0:.0f} s")
    if args.plot:
        plot(points, args.plot, args.move)


if __name__ == "__main__":
    main()
