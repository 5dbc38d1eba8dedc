"""FSDP (`contextflow-train --fsdp`, train/fsdp.py) on CPU with gloo, 2 processes under torchrun, tiny preset: the
first steps' losses and the weights equal single-process training's, the checkpoint is a plain servable one, and
an interrupted FSDP run resumes bit for bit.

The l1 head with --hold-last makes the loss a deterministic function of the batch (no flow noise, every chunk row
weighted), so 2 processes x 2 samples and 1 process x 4 samples compute the same mean and the same gradient;
LoRA on the action expert mixes frozen and trainable parameters in the sharded units, as the paper recipe does."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
import torch
from safetensors.torch import load_file
from train_fixtures import make_episodes, write_lerobot

from contextflow.model import load_checkpoint
from contextflow.train import cli

pytest.importorskip("pyarrow")

ARGS = ["--preset", "tiny", "--split", "none", "--steps", "3", "--save-every", "3", "--log-every", "1",
        "--head", "l1", "--hold-last", "--lora-rank", "4", "--device", "cpu", "--no-progress"]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("data") / "ds"
    return write_lerobot(root, make_episodes(tasks=3, per_task=3, length=16), version="v3.0")


def _torchrun(*args):
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": os.pathsep.join(sys.path)}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
           "-m", "contextflow.train", *args]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc


def _losses(out):
    return [float(r.split(",")[1]) for r in (out / "loss.csv").read_text().splitlines()[1:]]


def test_fsdp_two_processes_equal_one_process_and_resume_exactly(data, tmp_path):
    fsdp, single, cut = tmp_path / "fsdp", tmp_path / "single", tmp_path / "cut"
    _torchrun("--data", str(data), "--out", str(fsdp), *ARGS, "--batch-size", "2", "--fsdp")
    before = torch.get_num_threads()
    try:
        assert cli.main(["--data", str(data), "--out", str(single), *ARGS, "--batch-size", "4", "--threads", "1"]) == 0
    finally:
        torch.set_num_threads(before)
    record = json.loads((fsdp / "train_config.json").read_text())
    assert record["train"]["fsdp"] is True and record["world_size"] == 2
    a, b = _losses(fsdp), _losses(single)
    assert len(a) == 3 and a[0] != a[1]
    assert a == pytest.approx(b, rel=1e-5, abs=1e-6)  # steps 2 and 3 follow from sharded gradients and AdamW
    wa, wb = load_file(str(fsdp / "model.safetensors")), load_file(str(single / "model.safetensors"))
    assert wa.keys() == wb.keys() and not any("lora" in k for k in wa)  # gathered, LoRA merged: a plain checkpoint
    assert max((wa[k] - wb[k]).abs().max().item() for k in wa) < 1e-5
    assert load_checkpoint(fsdp).config.head == "l1"
    # interrupted after step 1, resumed by a fresh pair of FSDP processes: the same losses and weights, bit for bit
    _torchrun("--data", str(data), "--out", str(cut), *ARGS, "--batch-size", "2", "--fsdp", "--stop-at", "1")
    _torchrun("--data", str(data), "--out", str(cut), "--resume", "--device", "cpu", "--no-progress")
    assert _losses(cut) == a
    wc = load_file(str(cut / "model.safetensors"))
    assert all(torch.equal(wa[k], wc[k]) for k in wa)
