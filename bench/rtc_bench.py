"""Real-time chunking benchmark: synchronous vs naive asynchronous vs RTC chunk execution, in wall-clock real time.

    MUJOCO_GL=egl python -m bench.rtc_bench --aloha-ckpt CKPT --libero-ckpt checkpoints/default --libero-task 0 \\
        --latency 100 200 --trials 2 --control-hz 20 --out bench_results/rtc

For each sim (ALOHA transfer-cube, one LIBERO task) it serves the checkpoint (`contextflow-serve --torch-threads 1`)
and, for each injected latency, runs `contextflow-eval`'s loop (sim_clients/evaluate.py) three times: `--executor
sync` (wait for each chunk, replan every --replan steps), `async` (next chunk requested in the background, spliced
in at the measured delay), `rtc` (async with real-time chunking guidance through the Jacobian, the paper's) and
`rtc-nojac` (the Jacobian-free guidance, correction = error). Every run steps the sim at
--control-hz in wall-clock time and counts:
- success (only meaningful where the policy succeeds at all),
- control steps lost waiting for a chunk per trial (after the episode's first chunk),
- the switch ratio: mean |a_t - a_(t-1)| at chunk switches over the mean at the other steps (1 = no jump),
- the measured delay (control steps between a request and its chunk) and the mean round trip.
The last line is the ratio that matters: RTC's switch ratio against naive async's.

`--continuity` measures instead, through the wire and without a sim, how closely a new chunk's first `--delay` rows
follow the previous chunk's rest, guided against unguided with the same seeds, at each `--scales` correction scale
(one server per scale, `--correction-scale`):

    python -m bench.rtc_bench --continuity --scales 0 0.5 1

It replays one recorded episode of --data as the robot (its frames and states) with another episode of the same task
as the demo: at each start t, chunk k at frame t, then chunk k+1 at frame t + --replan with `rtc` = chunk k's rest
(delay --delay, horizon --replan) and without it; beside the first rows' distance it prints the step at the
executor's splice. Its last line is guided / unguided per scale (goal <= 0.5; docs/RTC.md "With the action prior").
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from contextflow.server.launch import start_server, stop_server

ROOT = Path(__file__).resolve().parents[1]
# name -> (contextflow-eval --executor, rtc jacobian); rtc-nojac: the Jacobian-free variant (correction = error)
EXECUTORS = {"sync": ("sync", None), "async": ("async", None), "rtc": ("rtc", None), "rtc-nojac": ("rtc", False)}


def record_demo(url: str, sim: str, suite: str | None, task: str, args: argparse.Namespace, folder: Path) -> Path:
    """One expert demo from a configuration no trial uses, saved once so every run of this sim sees the same demo."""
    from contextflow.client import ContextFlowClient
    from contextflow.sim_clients.evaluate import expert_demo
    from contextflow.sim_clients.sims import get_sim, select_tasks

    spec = get_sim(sim)
    suite = spec.check_suite(suite)
    (task_id,) = select_tasks(spec, suite, [task])
    with ContextFlowClient(url) as client:
        meta = client.meta
    env = spec.make_env(suite, task_id, tuple(meta.image_size), render=True, cameras=tuple(meta.cameras),
                        seed=args.seed, render_size=args.render_size, fast_render=True)
    try:
        demo, _ = expert_demo(spec, env, args.trials, args.seed, task_id)
    finally:
        env.close()
    folder.mkdir(parents=True, exist_ok=True)
    demo.save(folder / f"{sim}_demo.npz")
    return folder


def run(args: argparse.Namespace) -> list[dict]:
    import tempfile

    from contextflow.sim_clients.evaluate import EvalConfig, evaluate

    sims = []
    if args.aloha_ckpt:
        sims.append(("aloha", None, args.aloha_task, args.aloha_ckpt, args.aloha_demos, args.aloha_max_steps))
    if args.libero_ckpt:
        sims.append(("libero", args.libero_suite, str(args.libero_task), args.libero_ckpt, args.libero_demos,
                     args.libero_max_steps))
    rows = []
    scratch = Path(tempfile.mkdtemp(prefix="rtc_bench_"))
    for sim, suite, task, ckpt, demos, max_steps in sims:
        proc, url = start_server(["--ckpt", str(ckpt), "--torch-threads", "1"], timeout=300, echo=False)
        try:
            demos = demos or record_demo(url, sim, suite, task, args, scratch / sim)
            for latency in args.latency:
                for executor in args.executors:
                    mode, jacobian = EXECUTORS[executor]
                    started = time.perf_counter()
                    config = EvalConfig(url, sim, suite, [task], trials=args.trials, seed=args.seed,
                                        replan=args.replan, demo_from=demos, out=None, render_size=args.render_size,
                                        fast_render=True, max_steps=max_steps, progress=False, executor=mode,
                                        rtc_jacobian=jacobian, latency_ms=float(latency), control_hz=args.control_hz)
                    res = evaluate(config, log=lambda *a: None)
                    (t,) = res["tasks"]
                    x = t["execution"]
                    row = {"sim": sim, "task": t["task"], "latency_ms": latency, "executor": executor,
                           "rtc_served": res["rtc"], "successes": t["successes"], "trials": t["trials"],
                           "mean_steps": t["mean_steps"], **x, "seconds": round(time.perf_counter() - started, 1)}
                    rows.append(row)
                    print(f"{sim:6s} {latency:4d} ms {executor:9s}  success {t['successes']}/{t['trials']}  "
                          f"lost waiting {x['lost_waiting_per_trial']:5.1f}/trial  switch ratio "
                          f"{x['switch_ratio']:5.2f}  delay {x['mean_delay_steps']:4.1f} steps  round trip "
                          f"{x['mean_latency_ms']:5.0f} ms  late splices {x['late_switches']}  "
                          f"({row['seconds']:.0f} s)", flush=True)
        finally:
            stop_server(proc)
    return rows


def continuity(url: str, demo, run, starts: list[int], replan: int = 5, delay: int = 4,
               seed: int = 0, jacobian: bool | None = None) -> dict[str, float]:
    """Through the real client at `url`, means over `starts` with the same noise seed guided and unguided:
    "guided"/"unguided" |chunk[:delay] - prev[:delay]| of a new chunk against the previous chunk's rest `prev`,
    "guided_jump"/"unguided_jump" |chunk[delay] - prev[delay - 1]| (the step at the executor's splice) and "step"
    |prev[delay] - prev[delay - 1]| (that step without a switch). `demo` and `run` are Episodes: the demo sent, and
    the recorded episode whose frames t and t + replan are the two observations; `jacobian`: the request's (None:
    the server's default)."""
    from contextflow.client import ContextFlowClient

    def obs(t: int) -> dict:
        return {"images": {c: run.images[c][t] for c in run.images}, "state": run.state[t], "prompt": run.prompt}

    out: dict[str, list[float]] = {k: [] for k in ("guided", "unguided", "guided_jump", "unguided_jump", "step")}
    with ContextFlowClient(url) as client:
        client.set_demo(demo)
        for k, t in enumerate(starts):
            prev = client.infer(obs(t), seed=seed + 2 * k)[replan:]
            rtc = {"prev_actions": prev, "delay": delay, "horizon": replan,
                   **({} if jacobian is None else {"jacobian": jacobian})}
            for name, chunk in (("guided", client.infer(obs(t + replan), seed=seed + 2 * k + 1, rtc=rtc)),
                                ("unguided", client.infer(obs(t + replan), seed=seed + 2 * k + 1))):
                out[name].append(np.abs(chunk[:delay] - prev[:delay]).mean())
                out[name + "_jump"].append(np.abs(chunk[delay] - prev[delay - 1]).mean())
            out["step"].append(np.abs(prev[delay] - prev[delay - 1]).mean())
    return {k: float(np.mean(v)) for k, v in out.items()}


def run_continuity(args: argparse.Namespace) -> dict[float, dict[str, float]]:
    from contextflow.datasets import read_episodes

    episodes = read_episodes(args.data)
    demo, run = episodes[args.demo_episode], episodes[args.run_episode]
    starts = list(range(0, len(run.state) - args.replan, args.every))
    print(f"demo: {args.data} episode {args.demo_episode}; robot: episode {args.run_episode} ({run.prompt!r}), "
          f"{len(starts)} starts every {args.every} frames, replan {args.replan}, delay {args.delay}, guidance "
          f"{'Jacobian-free' if args.rtc_no_jacobian else 'the server default (through the Jacobian)'}", flush=True)
    out = {}
    for scale in args.scales:
        proc, url = start_server(["--ckpt", str(args.libero_ckpt), "--torch-threads", "1", "--correction-scale",
                                  str(scale)], timeout=300, echo=False)
        try:
            out[scale] = m = continuity(url, demo, run, starts, args.replan, args.delay, args.seed,
                                        False if args.rtc_no_jacobian else None)
        finally:
            stop_server(proc)
        print(f"correction scale {scale:g}: first {args.delay} rows vs the previous chunk's rest: guided "
              f"{m['guided']:.4f}, unguided {m['unguided']:.4f}, ratio {m['guided'] / m['unguided']:.2f}; jump at "
              f"the splice: guided {m['guided_jump']:.4f}, unguided {m['unguided_jump']:.4f} (a step without a "
              f"switch: {m['step']:.4f})", flush=True)
    print("guided / unguided: " + ", ".join(f"scale {s:g} {m['guided'] / m['unguided']:.2f}x" for s, m in out.items()))
    return out


def markdown(rows: list[dict], args: argparse.Namespace) -> str:
    lines = [f"{args.control_hz:g} Hz control in wall-clock time, replan/execution horizon {args.replan}, "
             f"{args.trials} trials per row, seed {args.seed}; trial length: ALOHA "
             f"{args.aloha_max_steps or 'the sim limit'} steps, LIBERO {args.libero_max_steps or 'the suite limit'}",
             "",
             "| sim | latency | executor | success | steps lost waiting / trial | switch ratio | "
             "jump at switches | jump elsewhere | delay (steps) | round trip (ms) | late splices | "
             "steps lost to the sim / trial |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['sim']} | {r['latency_ms']} ms | {r['executor']} | {r['successes']}/{r['trials']} | "
                     f"{r['lost_waiting_per_trial']:.1f} | **{r['switch_ratio']:.2f}** | {r['switch_jump']:.4f} | "
                     f"{r['other_jump']:.4f} | {r['mean_delay_steps']:.1f} | {r['mean_latency_ms']:.0f} | "
                     f"{r['late_switches']} | {r['lost_other_per_trial']:.1f} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--aloha-ckpt", help="checkpoint for ALOHA (state/actions 14; checkpoints/aloha: a suite configuration)")
    p.add_argument("--aloha-task", default="transfer_cube", help="the ALOHA task or suite configuration, e.g. "
                   "pick_place/banana/left (held out of checkpoints/aloha's training)")
    p.add_argument("--aloha-demos", help="demo folder for ALOHA (unset: the scripted expert records one)")
    p.add_argument("--libero-ckpt", default=str(ROOT / "checkpoints" / "default"), help="checkpoint for LIBERO "
                   "('' to skip)")
    p.add_argument("--libero-suite", default="libero_object")
    p.add_argument("--libero-task", default="0", help="task index, id or language")
    p.add_argument("--libero-demos", help="demo folder for LIBERO (unset: the scripted expert records one)")
    p.add_argument("--latency", type=int, nargs="+", default=[100, 200], help="injected latency per request, ms")
    p.add_argument("--trials", type=int, default=2)
    p.add_argument("--aloha-max-steps", type=int, default=200, help="cap ALOHA trials (0: the sim's 400)")
    p.add_argument("--libero-max-steps", type=int, default=0, help="cap LIBERO trials (0: the suite's limit)")
    p.add_argument("--replan", type=int, default=5)
    p.add_argument("--control-hz", type=float, default=20.0)
    p.add_argument("--render-size", type=int, default=128)
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--executors", nargs="+", choices=list(EXECUTORS), default=list(EXECUTORS))
    p.add_argument("--out", help="write rtc_bench.md and rtc_bench.json here")
    p.add_argument("--continuity", action="store_true", help="only the wire check of the new chunk's first rows "
                   "against the previous chunk's rest, per --scales (no sim)")
    p.add_argument("--scales", type=float, nargs="+", default=[0.0, 0.5, 1.0], help="--continuity: correction scales")
    p.add_argument("--data", default=str(ROOT / "data" / "incontext" / "libero_object"),
                   help="--continuity: the recorded episodes")
    p.add_argument("--demo-episode", type=int, default=0, help="--continuity: the demo's episode index")
    p.add_argument("--run-episode", type=int, default=1, help="--continuity: the robot's episode (same task)")
    p.add_argument("--every", type=int, default=10, help="--continuity: frames between starts")
    p.add_argument("--delay", type=int, default=4, help="--continuity: the delay sent (rows compared)")
    p.add_argument("--rtc-no-jacobian", action="store_true", help="--continuity: Jacobian-free guidance")
    args = p.parse_args(argv)
    if args.continuity:
        run_continuity(args)
        return 0
    os.environ.setdefault("MUJOCO_GL", "egl")
    rows = run(args)
    table = markdown(rows, args)
    print("\n" + table)
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "rtc_bench.md").write_text(table)
        (out / "rtc_bench.json").write_text(json.dumps({"args": vars(args), "rows": rows}, indent=2))
    for sim in dict.fromkeys(r["sim"] for r in rows):
        for latency in args.latency:
            by = {r["executor"]: r for r in rows if r["sim"] == sim and r["latency_ms"] == latency}
            ratios = ", ".join(f"{k} {r['switch_ratio']:.2f}" for k, r in by.items())
            lost = ", ".join(f"{k} {r['lost_waiting_per_trial']:.1f}" for k, r in by.items())
            print(f"{sim} {latency} ms: switch ratio {ratios}; steps lost waiting / trial {lost}")
    mean = {k: np.mean([r["switch_ratio"] for r in rows if r["executor"] == k]) for k in args.executors}
    if "async" in mean:
        print("switch ratio, mean over runs: " + ", ".join(f"{k} {v:.2f}" for k, v in mean.items())
              + "".join(f"; {k} {mean['async'] / v:.1f}x lower than naive async" for k, v in mean.items()
                        if k.startswith("rtc")))
    return 0


if __name__ == "__main__":
    sys.exit(main())
