"""The sealed held-out split (sim_clients/sealed_split.json): trials that standing figures are measured on are
refused by every command that runs trials unless it declares a standing measurement (--sealed), and the record a
measurement writes says which split its trials came from."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from contextflow.sim_clients import evaluate as eval_mod
from contextflow.sim_clients.sealed import Sealed, check, sealed_splits


def test_the_sealed_file_names_the_standing_splits_the_docs_report():
    named = {(s.sim, s.first, s.seed) for s in sealed_splits()}
    assert {("libero", 20, 11), ("libero", 40, 13), ("aloha", 200, 11)} <= named
    assert all(s.first < s.stop for s in sealed_splits())


def test_trials_touch_a_sealed_range_only_at_its_seed_and_inside_its_bounds():
    s = Sealed("aloha", 200, 300, 11, "x")
    assert s.touches("aloha", 299, 5, 11) and s.touches("aloha", 190, 11, 11)
    assert not s.touches("aloha", 190, 10, 11)  # 190-199: ends just before
    assert not s.touches("aloha", 300, 10, 11)  # starts just after
    assert not s.touches("aloha", 200, 10, 5)  # another seed: the tuning split
    assert not s.touches("libero", 200, 10, 11)


def test_check_refuses_sealed_trials_unless_declared_and_names_the_file_and_the_flag(caplog):
    assert check("cmd", "aloha", 100, 10, 5) == "open"
    with pytest.raises(ValueError, match=r"trials 195-204 at seed 11 touch the sealed held-out split "
                                         r"\(sim_clients/sealed_split.json: aloha trials 200-299 .*--sealed"):
        check("cmd", "aloha", 195, 10, 11)
    with caplog.at_level("WARNING", logger="contextflow.sealed"):
        assert check("cmd", "aloha", 200, 10, 11, sealed=True) == "sealed"
    assert "cmd: measuring on the sealed held-out split" in caplog.text


def test_contextflow_eval_refuses_the_sealed_split_before_starting_anything(tmp_path, capsys):
    out = tmp_path / "results"
    rc = eval_mod.main(["--policy", "replay", "--sim", "aloha", "--tasks", "uncap/blue_pen/left", "--trials", "1",
                        "--first-trial", "205", "--seed", "11", "--out", str(out), "--no-progress"])
    assert rc == 2 and not out.exists()
    assert "contextflow-eval: trial 205 at seed 11 touches the sealed held-out split" in capsys.readouterr().err


@pytest.mark.parametrize("flags, split", [(["--first-trial", "205", "--seed", "11", "--sealed"], "sealed"),
                                          (["--first-trial", "105", "--seed", "5"], "open")])
def test_an_eval_record_says_which_split_its_trials_came_from(tmp_path, flags, split):
    """A real ALOHA trial (the demo replayed open loop, 20 steps): results.json names the split and its file."""
    out = tmp_path / "results"
    rc = eval_mod.main(["--policy", "replay", "--sim", "aloha", "--tasks", "uncap/blue_pen/left", "--trials", "1",
                        "--max-steps", "20", "--out", str(out), "--no-progress", *flags])
    assert rc == 0
    results = json.loads((out / "results.json").read_text())
    assert results["split"] == {"name": split, "file": "sim_clients/sealed_split.json"}
    assert results["first_trial"] == int(flags[1]) and results["tasks"][0]["trials"] == 1


@pytest.mark.parametrize("module, flags", [
    ("bench.aloha_retarget", ["--configs", "uncap:seen", "--trials", "2", "--first-trial", "200", "--seed", "11",
                              "--out", "OUT"]),
    ("bench.incontext.localize_proxy", ["--first-init", "30", "--trials", "2", "--seed", "11", "--demos", "OUT"]),
    ("bench.incontext.confidence_proxy", ["--first-init", "45", "--trials", "2", "--seed", "13", "--out", "OUT"]),
    ("bench.incontext.displacement", ["--first-trial", "20", "--trials", "2", "--seed", "11", "--out", "OUT"]),
])
def test_tuning_benches_refuse_the_sealed_split(tmp_path, module, flags):
    flags = [str(tmp_path / "out.json") if f == "OUT" else f for f in flags]
    run = subprocess.run([sys.executable, "-m", module, *flags], capture_output=True, text=True, timeout=120)
    assert run.returncode != 0 and "touch the sealed held-out split" in run.stderr, run.stderr[-2000:]
    assert "--sealed" in run.stderr and not (tmp_path / "out.json").exists()
