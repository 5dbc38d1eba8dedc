"""The trainer end to end on the tiny model: loss goes down, resume is exact, LoRA merges into a plain checkpoint
the model loads, EMA, the checkpoint folder, the CLI, and a 2-process gloo DDP run under torchrun."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from contextflow.datasets import DatasetError, open_dataset
from contextflow.model import load_checkpoint
from contextflow.train import cli
from contextflow.train.lora import LoRALinear
from contextflow.train.recipes import get_recipe
from contextflow.train.trainer import Trainer, action_expert
from train_fixtures import make_episodes, write_lerobot, write_libero_hdf5

pytest.importorskip("pyarrow")


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("data") / "ds"
    return write_lerobot(root, make_episodes(tasks=3, per_task=3, length=16), version="v3.0")


def tiny(**kw):
    base = dict(steps=8, batch_size=4, warmup_steps=2, log_every=1, save_every=4, samples_per_demo=2)
    base.update(kw)
    return get_recipe("tiny", **base)


def test_short_run_lowers_the_loss(data, tmp_path):
    trainer = Trainer(data, tmp_path / "out", tiny(steps=60, batch_size=8, save_every=60, lr=2e-3, warmup_steps=5),
                      split="none", progress=False)
    losses = trainer.train().step_losses
    assert len(losses) == 60
    first, last = np.mean(losses[:10]), np.mean(losses[-10:])
    assert last < 0.8 * first, (first, last)


def test_resume_reproduces_the_uninterrupted_run(data, tmp_path):
    cfg = tiny(grad_accum=2, ema_decay=0.9, lora_rank=4)
    whole = Trainer(data, tmp_path / "a", cfg, split="none", progress=False).train()
    first = Trainer(data, tmp_path / "b", cfg, split="none", progress=False)
    part = first.train(stop_at=3)  # stops between checkpoints: saves at step 3
    assert part.step == 3
    again = Trainer(data, tmp_path / "b", cfg, split="none", progress=False)
    assert again.resume() == 3
    rest = again.train()
    assert part.step_losses + rest.step_losses == whole.step_losses  # bit for bit
    def key(rows):
        return [(r["step"], r["loss"], r["lr"]) for r in rows]

    assert key(rest.history) == key(whole.history)  # the loss curve too (timings aside)
    wa, wb = load_file(str(tmp_path / "a" / "model.safetensors")), load_file(str(tmp_path / "b" / "model.safetensors"))
    assert wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)


def test_lora_trains_adapters_and_merges_into_a_plain_checkpoint(data, tmp_path):
    trainer = Trainer(data, tmp_path / "out", tiny(steps=3, lora_rank=4, lora_alpha=8.0), split="none",
                      progress=False)
    expert = action_expert(trainer.policy)
    wrapped = [m for m in expert.modules() if isinstance(m, LoRALinear)]
    assert wrapped and len(trainer.lora_layers) == len(wrapped)
    base_before = {id(m): m.weight.detach().clone() for m in wrapped}
    assert not any(p.requires_grad for n, p in expert.named_parameters() if "lora_" not in n)
    trainer.train()
    assert all(torch.equal(m.weight, base_before[id(m)]) for m in wrapped)  # base frozen
    assert any(m.lora_b.abs().sum() > 0 for m in wrapped)  # adapters moved
    served = load_checkpoint(tmp_path / "out")  # strict load: plain keys only
    assert not any("lora" in k for k in served.state_dict())
    policy = trainer.policy.eval()
    sample = trainer.sampler.sample(0)
    obs, demo = [sample.observation], [sample.demo.to_wire()]
    noise = policy.make_noise([7])
    np.testing.assert_allclose(served.sample_actions_uncached(obs, demo, noise=noise),
                               policy.sample_actions_uncached(obs, demo, noise=noise), atol=1e-4)
    np.testing.assert_allclose(served.norm_stats.action_mean, trainer.stats.action_mean)


def test_ema_weights_are_what_the_checkpoint_holds(data, tmp_path):
    trainer = Trainer(data, tmp_path / "out", tiny(steps=2, ema_decay=0.5, save_every=2), split="none",
                      progress=False)
    trainer.train()
    stored = load_file(str(tmp_path / "out" / "model.safetensors"))
    live = dict(trainer.policy.named_parameters())
    name = "text_embed.weight"
    assert torch.allclose(stored[name], trainer.ema.shadow[name])
    assert not torch.equal(stored[name], live[name].detach())


def test_checkpoint_folder_and_records(data, tmp_path):
    out = tmp_path / "out"
    Trainer(data, out, tiny(steps=6, save_every=2, keep_checkpoints=2, log_every=2), split="paper",
            progress=False).train()
    for name in ("model.safetensors", "config.json", "norm_stats.json", "split.json", "train_config.json",
                 "loss.csv", "loss.png", "latest.json"):
        assert (out / name).is_file(), name
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["step_000004", "step_000006"]
    assert json.loads((out / "latest.json").read_text())["step"] == 6
    split = json.loads((out / "split.json").read_text())
    assert split["split"] == "paper" and split["unseen_tasks"] == [] and len(split["seen_tasks"]) == 3
    assert split["features"]["cameras"] == {"image": "image", "wrist_image": "wrist_image"}
    rows = (out / "loss.csv").read_text().splitlines()
    assert rows[0].startswith("step,loss,lr") and [r.split(",")[0] for r in rows[1:]] == ["2", "4", "6"]
    # the loss per action dim beside the total (what the total hides: a noisy dim at its floor, an underfit one)
    from contextflow.train.curve import read_csv

    curve = read_csv(out / "loss.csv")
    dims = [f"loss_d{i}" for i in range(7)]
    assert rows[0].split(",")[5:] == dims and all(r[k] >= 0 for r in curve for k in dims)
    assert all(abs(np.mean([r[k] for k in dims]) - r["loss"]) < 0.05 * r["loss"] for r in curve)
    state = out / "checkpoints" / "step_000006" / "train_state"
    assert {p.name for p in state.iterdir()} >= {"weights.safetensors", "optimizer.safetensors", "optimizer.json",
                                                "rng_rank0.safetensors", "state.json"}
    assert load_checkpoint(out / "checkpoints" / "step_000004").config.preset == "tiny"


def test_split_that_holds_out_everything_is_refused(tmp_path, data):
    (tmp_path / "split.json").write_text(json.dumps({"unseen": open_dataset(data).tasks}))
    with pytest.raises(ValueError, match="nothing to train on"):
        Trainer(data, tmp_path / "out", tiny(), split=str(tmp_path / "split.json"), progress=False)


def test_split_entry_that_matches_no_task_is_refused_before_training(tmp_path, data):
    (tmp_path / "split.json").write_text(json.dumps({"seen": ["no such task"]}))
    with pytest.raises(DatasetError, match="'no such task' match no task"):
        Trainer(data, tmp_path / "out", tiny(), split=str(tmp_path / "split.json"), progress=False)


def test_cli_trains_resumes_and_extends(data, tmp_path, capsys):
    out = tmp_path / "ckpt"
    args = ["--data", str(data), "--out", str(out), "--recipe", "tiny", "--split", "none", "--batch-size", "2",
            "--save-every", "2", "--log-every", "1", "--threads", "1"]
    assert cli.main([*args, "--steps", "4", "--stop-at", "2"]) == 0
    assert cli.main(["--data", str(data), "--out", str(out), "--resume", "--no-progress"]) == 0
    assert json.loads((out / "latest.json").read_text())["step"] == 4
    assert cli.main(["--data", str(data), "--out", str(out), "--resume", "--steps", "5", "--no-progress"]) == 0
    assert "step 5/5" in capsys.readouterr().out
    steps = [r.split(",")[0] for r in (out / "loss.csv").read_text().splitlines()[1:]]
    assert steps == ["1", "2", "3", "4", "5"]
    assert cli.main(["--data", str(tmp_path / "nothing"), "--out", str(out)]) == 2
    assert "nothing" in capsys.readouterr().err


def test_cli_init_extends_a_patch_checkpoint_with_a_conv_stem(data, tmp_path, capsys):
    """--init with --vision-stem patch_conv: the run starts from the checkpoint's weights plus a zero-started conv
    stem, trains it and serves it; a trained stem cannot be swapped for another; a new run takes any stem."""
    args = ["--data", str(data), "--recipe", "tiny", "--split", "none", "--batch-size", "2", "--threads", "1",
            "--no-progress"]
    assert cli.main([*args, "--out", str(tmp_path / "base"), "--steps", "2"]) == 0
    assert cli.main([*args, "--out", str(tmp_path / "both"), "--steps", "3", "--init", str(tmp_path / "base"),
                     "--vision-stem", "patch_conv"]) == 0
    policy = load_checkpoint(tmp_path / "both")
    assert policy.config.vision.stem == "patch_conv"
    assert float(policy.vision.stem.net[-1].weight.abs().sum()) > 0  # it trained
    base = load_checkpoint(tmp_path / "base").state_dict()
    assert all(k in policy.state_dict() for k in base)
    assert cli.main([*args, "--out", str(tmp_path / "no"), "--steps", "1", "--init", str(tmp_path / "both"),
                     "--vision-stem", "conv"]) == 2
    assert "can only be extended" in capsys.readouterr().err
    assert cli.main([*args, "--out", str(tmp_path / "conv"), "--steps", "1", "--vision-stem", "conv"]) == 0
    assert load_checkpoint(tmp_path / "conv").config.vision.stem == "conv"  # a new run takes any stem


def test_cli_init_to_an_ablation_variant_replaces_the_demo_encoder_only(data, tmp_path):
    """--init with --variant text_only or plain (the ablations from the same weights): the trained demo encoder is
    left behind (plain's own projections start fresh), every other weight starts from the checkpoint unchanged, and
    the result trains and loads as that variant."""
    args = ["--data", str(data), "--recipe", "tiny", "--split", "none", "--batch-size", "2", "--threads", "1",
            "--no-progress"]
    assert cli.main([*args, "--out", str(tmp_path / "base"), "--steps", "2"]) == 0
    args += ["--lr", "1e-9", "--min-lr", "1e-9"]  # the carried weights stay where --init left them (to 1e-6)
    base = load_checkpoint(tmp_path / "base")
    for variant in ("text_only", "plain"):
        assert cli.main([*args, "--out", str(tmp_path / variant), "--steps", "1", "--init", str(tmp_path / "base"),
                         "--variant", variant]) == 0
        new = load_checkpoint(tmp_path / variant)
        assert base.config.variant == "contextflow" and new.config.variant == variant
        old_sd, new_sd = base.state_dict(), new.state_dict()
        left, added = set(old_sd) - set(new_sd), set(new_sd) - set(old_sd)
        assert left and all(k.startswith("demo_encoder.") for k in left | added)
        assert bool(added) == (variant == "plain")
        assert all(torch.allclose(old_sd[k].float(), new_sd[k].float(), atol=1e-6) for k in set(old_sd) & set(new_sd))


def test_cli_preset_is_the_old_name_of_recipe(data, tmp_path):
    """contextflow-train's --recipe was --preset (and --attention demo_obs_joint was paper): the old flags still
    train, with the recipe and mode they name."""
    out = tmp_path / "ckpt"
    assert cli.main(["--data", str(data), "--out", str(out), "--preset", "tiny", "--steps", "1", "--batch-size", "2",
                     "--attention", "paper", "--no-progress", "--threads", "1"]) == 0
    saved = json.loads((out / "train_config.json").read_text())
    assert saved["train"]["recipe"] == "tiny" and saved["model_overrides"] == {"attention": "demo_obs_joint"}
    assert load_checkpoint(out).config.attention == "demo_obs_joint"
    with pytest.raises(SystemExit, match="uses recipe 'tiny', not 'cpu'"):
        cli.main(["--data", str(data), "--out", str(out), "--resume", "--preset", "cpu"])


def test_cli_on_libero_hdf5(tmp_path):
    eps = make_episodes(tasks=2, per_task=2, length=10, size=(32, 32))
    for t in range(2):
        write_libero_hdf5(tmp_path / "suite" / f"task_{t}_demo.hdf5", [e for e in eps if e.task == f"task number {t}"])
    out = tmp_path / "ckpt"
    assert cli.main(["--data", str(tmp_path / "suite"), "--out", str(out), "--preset", "tiny", "--steps", "2",
                     "--batch-size", "2", "--no-progress", "--threads", "1"]) == 0
    assert load_checkpoint(out).config.cameras == ("image", "wrist_image")


def _torchrun(data, out, *extra):
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": os.pathsep.join(sys.path)}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
           "-m", "contextflow.train", "--data", str(data), "--out", str(out), "--device", "cpu", "--no-progress",
           *extra]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc


def _losses(out):
    return [r.split(",")[:2] for r in (out / "loss.csv").read_text().splitlines()[1:]]


def test_torchrun_two_process_gloo_ddp_and_exact_resume(data, tmp_path):
    args = ["--preset", "tiny", "--split", "none", "--steps", "3", "--batch-size", "2", "--save-every", "3",
            "--log-every", "1"]
    proc = _torchrun(data, tmp_path / "ddp", *args)
    out = tmp_path / "ddp"
    assert json.loads((out / "train_config.json").read_text())["world_size"] == 2
    state = out / "checkpoints" / "step_000003" / "train_state"
    assert (state / "rng_rank0.safetensors").is_file() and (state / "rng_rank1.safetensors").is_file()
    assert load_checkpoint(out).config.preset == "tiny"
    assert proc.stdout.count("contextflow-train: step 3/3") == 1  # only rank 0 reports
    # interrupted after step 1, resumed by a fresh pair of processes: the same losses, bit for bit
    _torchrun(data, tmp_path / "cut", *args, "--stop-at", "1")
    _torchrun(data, tmp_path / "cut", "--resume")
    assert _losses(tmp_path / "cut") == _losses(out) and len(_losses(out)) == 3


def test_bf16_autocast_step_runs(data, tmp_path):
    """The GPU path's autocast, exercised on CPU: one step gives a finite loss."""
    trainer = Trainer(data, tmp_path / "out", tiny(steps=1, precision="bf16", save_every=1), split="none",
                      progress=False)
    assert np.isfinite(trainer.train().step_losses).all()


def test_loader_workers_give_the_same_run(data, tmp_path):
    cfg = tiny(steps=2, save_every=2)
    inline = Trainer(data, tmp_path / "a", cfg, split="none", progress=False).train().step_losses
    workers = Trainer(data, tmp_path / "b", cfg.replace(workers=1), split="none", progress=False).train().step_losses
    assert inline == workers


def test_validation_loss_on_held_out_episodes_in_loss_csv_and_tensorboard(data, tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from contextflow.train.curve import read_csv

    out = tmp_path / "out"
    trainer = Trainer(data, out, tiny(steps=6, save_every=3, log_every=2, val_episodes=1, val_samples=8),
                      split="none", progress=False, tensorboard=True)
    try:
        # each task's last episode validates; its frames are never trained on, its demos are training episodes
        tasks = {trainer.reader.episodes[i].task for i in trainer.val_episodes}
        assert len(trainer.val_episodes) == 3 and len(tasks) == 3
        assert not set(trainer.val_episodes) & set(trainer.train_episodes)
        assert {trainer.sampler.plan(k)[0] for k in range(200)} <= set(trainer.train_episodes)
        plans = [trainer.val_sampler.plan(k) for k in range(50)]
        assert all(ep in trainer.val_episodes and demo in trainer.train_episodes for ep, _, demo in plans)
        # the same samples and noise every time, and the training RNG is left alone
        rng = torch.get_rng_state()
        first, again = trainer.validate(), trainer.validate()
        assert torch.equal(rng, torch.get_rng_state()) and first == again and first["val_loss"] > 0
        trainer.train()
    finally:
        trainer.close()
    rows = read_csv(out / "loss.csv")
    val = {r["step"]: r["val_loss"] for r in rows if "val_loss" in r}
    assert sorted(val) == [3, 6] and all(v > 0 for v in val.values())
    assert all(f"val_loss_d{i}" in r for r in rows if "val_loss" in r for i in range(7))
    assert [r["step"] for r in rows] == [2, 3, 4, 6]  # a validation step gets its row
    assert json.loads((out / "split.json").read_text())["validation_episodes"] == trainer.val_episodes
    events = EventAccumulator(str(out / "tensorboard"))
    events.Reload()
    assert {"train/loss", "val/loss", "lr", "train/loss_d0", "val/loss_d6"} <= set(events.Tags()["scalars"])
    logged = {e.step: e.value for e in events.Scalars("val/loss")}
    assert logged.keys() == val.keys() and all(abs(logged[s] - val[s]) < 1e-5 for s in val)


def test_validation_needs_episodes_to_spare(data, tmp_path, caplog):
    trainer = Trainer(data, tmp_path / "out", tiny(val_episodes=2), split="none", progress=False)
    try:  # 3 episodes per task: giving 2 would leave 1 to train on, so none validate
        assert trainer.val_episodes == [] and trainer.val_sampler is None and trainer.validate() == {}
    finally:
        trainer.close()
    assert "no validation loss" in caplog.text
