"""The committed recipes (recipes/checkpoints.toml) say what made each checkpoint: every checkpoint has one, every
run's flags resolve to the train config its checkpoint recorded, and its wall time is its loss.csv's. No training
here: CI's smoke run (`make checkpoint SMOKE=1`) trains each chain for a few steps."""

from __future__ import annotations

import csv
import importlib.util
import io
import json
import subprocess
from pathlib import Path

import pytest

from contextflow.train.recipes import RETIRED_TRAIN_FIELDS, TrainConfig

ROOT = Path(__file__).resolve().parent.parent
spec = importlib.util.spec_from_file_location("recipe_run", ROOT / "recipes" / "run.py")
recipe_run = importlib.util.module_from_spec(spec)
spec.loader.exec_module(recipe_run)
RECIPES = recipe_run.load()
RUNS = sorted(RECIPES["runs"])


# A copy of each bundled-and-replaced record (train_config.json, config.json and loss.csv's header and last row), so
# a shallow clone (CI's) checks every run as a full one does; where the history holds the commit, the copy is checked
# against it on every read.
RECORD_COPIES = ROOT / "tests" / "data" / "recipe_records"


def record_file(run: str, name: str) -> str:
    """A file of the folder `run` wrote: from the working tree, or from the commit that bundled it (its committed
    copy under tests/data/recipe_records, the same as the commit's where this checkout's history holds it); for
    loss.csv of an old commit, its header and last row."""
    commit, _, folder = RECIPES["runs"][run]["record"].rpartition(":")
    if not commit:
        return (ROOT / folder / name).read_text()
    copy = RECORD_COPIES / commit / folder / (name.replace(".csv", "_last_row.csv") if name == "loss.csv" else name)
    assert copy.exists(), f"{copy.relative_to(ROOT)}: no copy of {commit}:{folder}/{name} (git show writes it)"
    text = copy.read_text()
    got = subprocess.run(["git", "show", f"{commit}:{folder}/{name}"], cwd=ROOT, capture_output=True, text=True)
    if got.returncode == 0:  # a full clone: the copy is the commit's (loss.csv: its header and last row)
        lines = got.stdout.splitlines(keepends=True)
        assert text == (lines[0] + lines[-1] if name == "loss.csv" else got.stdout), f"{copy} differs from {commit}"
    return text


def resolved(run: str) -> tuple[dict, dict]:
    """(train config, model overrides) that contextflow-train makes of the run's flags (a resumed run: the flags
    of the run it continues, then its own)."""
    from contextflow.train import cli

    spec = RECIPES["runs"][run]
    argv = recipe_run.train_argv(RECIPES, run, Path("runs/recipes"))
    if "resume" in spec:
        argv = recipe_run.train_argv(RECIPES, spec["resume"], Path("runs/recipes")) + argv
        argv = [a for a in argv if a != "--resume"]
    cfg, _, _, overrides = cli.resolve_run(cli.build_parser().parse_args(argv))
    return cfg.to_dict(), overrides


def test_every_checkpoint_has_a_recipe():
    folders = {p.parent.name for p in (ROOT / "checkpoints").glob("*/model.safetensors")}
    assert folders == set(RECIPES["checkpoints"])
    for name in RECIPES["checkpoints"]:
        runs = recipe_run.chain(RECIPES, name)
        first = RECIPES["runs"][runs[0]]  # every chain starts from scratch: no parent, no --init
        assert "parent" not in first and "--init" not in first["flags"], (name, runs[0])
        assert RECIPES["runs"][runs[-1]]["record"] == f"checkpoints/{name}"


def test_a_checkpoints_sampling_json_is_its_recipes():
    """sampling.json (how a checkpoint is served) is part of what the recipe rebuilds."""
    for name, ckpt in RECIPES["checkpoints"].items():
        path = ROOT / "checkpoints" / name / "sampling.json"
        assert (json.loads(path.read_text()) if path.exists() else None) == ckpt.get("sampling"), name


RECORDED = [run for run in RUNS if "record" in RECIPES["runs"][run]]  # the ablations' runs were lost


@pytest.mark.parametrize("run", RECORDED)
def test_run_flags_are_what_its_checkpoint_recorded(run):
    recorded = json.loads(record_file(run, "train_config.json"))
    cfg, overrides = resolved(run)
    # older runs recorded fewer fields: compare the ones they did, less the retired ones (which held their no-op
    # values, or TrainConfig.from_dict would refuse the record)
    train = TrainConfig.from_dict(recorded["train"]).to_dict()
    train = {k: train[k] for k in recorded["train"] if k not in RETIRED_TRAIN_FIELDS}
    assert {k: cfg[k] for k in train} == train
    numerics = overrides.pop("numerics", None) or RECIPES["runs"][run].get("numerics")
    assert overrides == recorded["model_overrides"]
    if numerics is not None:  # a config.json written before ModelConfig.numerics existed loads as "legacy"
        assert json.loads(record_file(run, "config.json")).get("numerics", "legacy") == numerics


@pytest.mark.parametrize("run", RECORDED)
def test_wall_time_is_its_loss_csv(run):
    def elapsed(r: str) -> float:
        return float(list(csv.DictReader(io.StringIO(record_file(r, "loss.csv"))))[-1]["elapsed_s"])

    spec = RECIPES["runs"][run]
    total = elapsed(run)
    before = elapsed(spec["resume"]) if "resume" in spec else 0.0
    assert spec["wall_s"] == round(total - before)


def test_smoke_flags_come_last_and_resumed_runs_go_further(tmp_path):
    argv = recipe_run.train_argv(RECIPES, "scratch_2000", tmp_path, smoke=True)
    assert argv[-2:] == ["--steps", str(2 * recipe_run.SMOKE_STEPS)] and "--resume" in argv
    argv = recipe_run.train_argv(RECIPES, "demo_track_prior", tmp_path)
    assert argv[argv.index("--init") + 1] == str(tmp_path / "object_variety")


def test_ablations_start_from_the_defaults_parent_and_resolve():
    for name, spec in RECIPES["ablations"].items():
        assert recipe_run.chain(RECIPES, name)[:-1] == recipe_run.chain(RECIPES, "default")[:-1]
        cfg, overrides = resolved(spec["run"])
        assert cfg["steps"] == 500 and overrides["variant"] == name


@pytest.mark.timeout(600)
def test_every_chain_runs_two_steps_a_run_and_rebuilds_the_committed_config(tmp_path):
    """The recipes' smoke run (what `make checkpoint SMOKE=1 RECIPE=...` does): every checkpoint's and ablation's
    chain, 2 steps a run, real contextflow-train on the committed data; each rebuilt config.json as committed."""
    import sys

    names = [*RECIPES["checkpoints"], *RECIPES["ablations"]]
    run = subprocess.run([sys.executable, str(ROOT / "recipes" / "run.py"), *names, "--smoke", "--out",
                          str(tmp_path)], capture_output=True, text=True, timeout=580, cwd=ROOT)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    for name in RECIPES["checkpoints"]:
        assert f"recipes: {name} -> " in run.stdout and (tmp_path / name / "model.safetensors").exists()
    assert run.stdout.count("config.json as committed") == len(RECIPES["checkpoints"])
    assert json.loads((tmp_path / "default" / "sampling.json").read_text()) == RECIPES["checkpoints"]["default"][
        "sampling"]
