"""Rebuild a checkpoint of checkpoints/ from its committed recipe (recipes/checkpoints.toml).

    python recipes/run.py default [variety_s8 ...] [--eval] [--smoke] [--print] [--out runs/recipes] [--extra FLAGS]

Runs each checkpoint's chain of contextflow-train runs, oldest first, each into OUT/RUN (a run already done with
the same command is kept), writes the checkpoint's serving settings into a copy of the last run, OUT/NAME, says
whether its config.json is checkpoints/NAME's, and with --eval evaluates that copy as docs/RESULTS.md did
(bench/incontext/run.sh STAGES="demos ckpt"). --smoke trains 2 optimizer steps per run on small fp32 batches (CI:
the chain's flags, extensions and config, not its quality). A name of `[unbundled]` (its recipe committed, its
checkpoint not yet: `aloha`) rebuilds the same way; its `split` file becomes split.json's held-out configurations.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
RECIPES = ROOT / "recipes" / "checkpoints.toml"
SMOKE_STEPS = 2
SMOKE_FLAGS = ["--batch-size", "4", "--samples-per-demo", "2", "--precision", "fp32", "--log-every", "1"]
DONE = "recipe.json"  # written into a run's folder when it finished: the command that made it


def load(path: Path = RECIPES) -> dict:
    return tomllib.loads(path.read_text())


def target(recipes: dict, name: str) -> dict:
    """A checkpoint's recipe (checkpoints/NAME), an ablation's (measured in docs/RESULTS.md, not kept), or an
    unbundled checkpoint's (its recipe committed, checkpoints/NAME not yet)."""
    targets = {**recipes["ablations"], **recipes.get("unbundled", {}), **recipes["checkpoints"]}
    if name not in targets:
        raise SystemExit(f"recipes/run.py: no recipe {name!r}; known: {sorted(targets)}")
    return targets[name]


def chain(recipes: dict, name: str) -> list[str]:
    """The runs that make checkpoint (or ablation) `name`, oldest first."""
    runs, run = [], target(recipes, name)["run"]
    while run:
        runs.append(run)
        spec = recipes["runs"][run]
        run = spec.get("parent") or spec.get("resume")
    return runs[::-1]


def smoke_steps(recipes: dict, run: str) -> int:
    """--smoke's steps: a resumed run must go past the run it resumes."""
    resumed = recipes["runs"][run].get("resume")
    return SMOKE_STEPS + (smoke_steps(recipes, resumed) if resumed else 0)


def train_argv(recipes: dict, run: str, out: Path, smoke: bool = False, extra: list[str] = ()) -> list[str]:
    """contextflow-train's arguments for `run`, its outputs under `out` (later flags win, as argparse reads them)."""
    spec = recipes["runs"][run]
    data = [folder for key in spec["data"] for folder in recipes["data"][key]]
    parent = str(out / spec["parent"]) if "parent" in spec else ""
    flags = [flag.replace("{parent}", parent) for flag in spec["flags"]]
    argv = ["--data", *data, "--out", str(out / run), *recipes["common"], *flags, "--no-progress", *extra]
    if smoke:
        argv += [*SMOKE_FLAGS, "--steps", str(smoke_steps(recipes, run))]
    return argv


def contextflow_train(argv: list[str], numerics: str | None = None) -> int:
    """contextflow-train ARGV in this process; `numerics` (a recipe's older run) joins the new model's overrides,
    as contextflow-train has no flag for it."""
    from contextflow.train import cli

    if numerics is None:
        return cli.main(argv)
    resolve = cli.resolve_run

    def with_numerics(args: argparse.Namespace):
        cfg, split, features, overrides = resolve(args)
        return cfg, split, features, overrides if args.resume else {**overrides, "numerics": numerics}

    cli.resolve_run = with_numerics
    try:
        return cli.main(argv)
    finally:
        cli.resolve_run = resolve


def run_chain(recipes: dict, name: str, out: Path, smoke: bool, extra: list[str], trained: set[str]) -> Path:
    """Train every run of `name`'s chain not yet done (a smoke run: not yet `trained` by this call), adding it to
    `trained`; -> the servable checkpoint folder out/name."""
    from contextflow.train.trainer import SERVABLE

    final, ckpt = out / name, target(recipes, name)
    if ckpt["run"] == name:  # the servable copy would replace the run it copies from
        raise SystemExit(f"recipes/run.py: checkpoint {name!r} has the name of its run: rename one")
    for run in chain(recipes, name):
        spec, folder = recipes["runs"][run], out / run
        argv = train_argv(recipes, run, out, smoke, extra)
        done = folder / DONE
        if run in trained or not smoke and done.is_file() and json.loads(done.read_text())["argv"] == argv:
            print(f"recipes: {run} done ({folder})", flush=True)
            continue
        shutil.rmtree(folder, ignore_errors=True)
        if "resume" in spec:  # a copy of the run it continues, optimizer and schedule included
            shutil.copytree(out / spec["resume"], folder)
            (folder / DONE).unlink()
        print(f"recipes: {run}: contextflow-train {shlex.join(argv)}", flush=True)
        if contextflow_train(argv, spec.get("numerics")) != 0:
            raise SystemExit(f"recipes/run.py: run {run} failed")
        done.write_text(json.dumps({"argv": argv}, indent=1))
        trained.add(run)
    shutil.rmtree(final, ignore_errors=True)
    final.mkdir(parents=True)
    for f in (*SERVABLE, "loss.csv"):
        shutil.copy2(out / ckpt["run"] / f, final / f)
    if "sampling" in ckpt:  # how it is served (model/sampling.py), beside the weights as in checkpoints/NAME
        (final / "sampling.json").write_text(json.dumps(ckpt["sampling"], indent=2) + "\n")
    if "split" in ckpt:
        (final / "split.json").write_text(json.dumps(configuration_split(ckpt["split"], final), indent=1))
    return final


def configuration_split(path: str, final: Path) -> dict:
    """split.json of a checkpoint whose data holds only the seen configurations of a committed split file (the
    ALOHA suites': {"suites": {suite: {"seen": [names], "unseen": [names]}}}): the held-out configurations as
    `unseen_rule`, by the names contextflow-eval --tasks takes, beside what training recorded. Refuses (SystemExit)
    a run whose training data held a held-out configuration's episodes."""
    from contextflow.datasets import task_key
    from contextflow.sim_clients.aloha_suites import CONFIGS

    suites = json.loads((ROOT / path).read_text())["suites"]
    unseen = sorted(n for s in suites.values() for n in s["unseen"])
    trained = json.loads((final / "split.json").read_text())
    leaked = [n for n in unseen if task_key(CONFIGS[n].prompt) in map(task_key, trained["seen_tasks"])]
    if leaked:
        raise SystemExit(f"recipes/run.py: the training data holds held-out configurations {leaked} ({path})")
    return {"split": path, "unseen_rule": unseen, "seen_rule": sorted(n for s in suites.values() for n in s["seen"]),
            "seen_tasks": trained["seen_tasks"], "unseen_tasks": [], "trained_split": trained["split"]}


def config_differences(final: Path, name: str) -> dict:
    """{field: (rebuilt, committed)} where the rebuilt model config differs from checkpoints/NAME's (as loaded: a
    field the committed config.json predates reads as its default)."""
    from contextflow.model.config import ModelConfig

    rebuilt, committed = (ModelConfig.from_dict(json.loads((d / "config.json").read_text())).to_dict()
                          for d in (final, ROOT / "checkpoints" / name))
    return {k: (rebuilt.get(k), committed.get(k)) for k in rebuilt.keys() | committed.keys()
            if rebuilt.get(k) != committed.get(k)}


def eval_env(recipes: dict, name: str, ckpt: Path, out: Path) -> dict[str, str]:
    """bench/incontext/run.sh's environment for the checkpoint's evaluation."""
    return {"STAGES": "demos ckpt", "DEMOS_ONLY": "1", "CKPT": str(ckpt), "OUT": str(out / f"{name}_eval"),
            **target(recipes, name)["eval"]}


def print_commands(recipes: dict, name: str, out: Path, smoke: bool, extra: list[str]) -> None:
    for run in chain(recipes, name):
        spec = recipes["runs"][run]
        when = f"{spec['wall_s']} s when it ran" if "wall_s" in spec else "not run to the end yet"
        print(f"# {run} ({spec['date']}): {spec['what']}; {when}")
        if "resume" in spec:
            print(f"cp -r {out / spec['resume']} {out / run}")
        if "numerics" in spec:
            print(f"# with the model override numerics={spec['numerics']} (recipes/run.py passes it)")
        if "deviation" in spec:
            print(f"# differs from the original: {spec['deviation']}")
        print("contextflow-train " + shlex.join(train_argv(recipes, run, out, smoke, extra)))
    ckpt = target(recipes, name)
    print(f"# {out / name}: {out / ckpt['run']}'s servable files"
          + (f", sampling.json = {ckpt['sampling']}" if "sampling" in ckpt else ""))
    if "eval" in ckpt:
        env = eval_env(recipes, name, out / name, out)
        print(" ".join(f"{k}={shlex.quote(v)}" for k, v in env.items()) + " bench/incontext/run.sh"
              f"   # {ckpt['figures']}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("names", nargs="+", metavar="name", help="the checkpoints to rebuild (folders of checkpoints/)")
    p.add_argument("--out", type=Path, default=ROOT / "runs" / "recipes", help="where the runs go")
    p.add_argument("--smoke", action="store_true", help=f"{SMOKE_STEPS} steps per run, small fp32 batches")
    p.add_argument("--eval", action="store_true", help="evaluate the rebuilt checkpoint as RESULTS did")
    p.add_argument("--print", action="store_true", help="print the commands, run nothing")
    p.add_argument("--extra", default="", help="flags appended to every run (e.g. '--precision fp32' on a CPU "
                                               "without AMX, where bf16 is 7x slower)")
    args = p.parse_args(argv)
    recipes, extra = load(), shlex.split(args.extra)
    out = args.out.resolve()
    if out.is_relative_to(ROOT):  # commands a reader can paste from the repository root
        out = out.relative_to(ROOT)
    if args.print:
        for name in args.names:
            print_commands(recipes, name, out, args.smoke, extra)
        return 0
    no_eval = [n for n in args.names if args.eval and "eval" not in target(recipes, n)]
    if no_eval:
        raise SystemExit(f"recipes/run.py: --eval: no evaluation recorded for {no_eval}")
    os.chdir(ROOT)  # the recipes name data folders from the repository root
    trained: set[str] = set()
    for name in args.names:
        final = run_chain(recipes, name, out, args.smoke, extra, trained)
        differences = config_differences(final, name) if name in recipes["checkpoints"] else {}
        print(f"recipes: {name} -> {final}" + ("" if name not in recipes["checkpoints"] else "; config.json " + (
            f"differs from checkpoints/{name}'s: {differences}" if differences else "as committed")), flush=True)
        if differences and args.smoke:
            return 1
        if args.eval:
            env = {**os.environ, **eval_env(recipes, name, final, out)}
            if subprocess.run(["bench/incontext/run.sh"], env=env, check=False).returncode:
                return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
