"""The trainer: dataset -> split -> stats -> in-context samples -> AdamW steps -> checkpoints the server loads.

Output folder `out/`:
  model.safetensors, config.json, norm_stats.json   the latest servable model (`contextflow-serve --ckpt out`)
  split.json, train_config.json                     the task split and the recipe it was trained with
  loss.csv, loss.png                                the loss curve
  checkpoints/step_NNNNNN/                          every `save_every` steps: the same files + train_state/
  latest.json                                       which step folder `--resume` continues from
  tokenizer.model                                   with a SentencePiece tokenizer (--tokenizer), beside the weights

Starting points: random (the model preset), `init` (a ContextFlow checkpoint, extended by the run's model overrides:
train/extend.py) or `init_pi0` (pi0's SigLIP, action expert and projections: model/pi0.py). The data is train/data.py's,
the objective train/losses.py's; `config.fsdp` shards over the processes (train/fsdp.py) instead of DDP.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import nn

from ..model import ContextFlowPolicy, build_policy, save_checkpoint
from ..model.checkpoint import TOKENIZER
from ..model.text import SentencePieceTokenizer
from . import curve, distributed
from .aux import AuxHeads, LabeledBatch
from .batches import MicroBatches
from .data import dataset_record, load_training_data
from .ema import EMA
from .losses import LossModule
from .lora import apply_lora, merged_state_dict
from .recipes import TrainConfig
from .schedule import cosine_lr
from .split import SPLIT_FILE
from .state import (latest_step_folder, load_train_state, read_state_info, rng_state, save_train_state,
                    write_latest)

log = logging.getLogger("contextflow.train")
SERVABLE = ("model.safetensors", "config.json", "norm_stats.json", SPLIT_FILE, "train_config.json")


def action_expert(policy: ContextFlowPolicy) -> nn.Module:
    """The action expert's transformer layers (where the paper puts LoRA)."""
    return policy.action_expert


@dataclass
class RunResult:
    out: Path
    step: int
    history: list[dict] = field(default_factory=list)  # loss rows
    step_losses: list[float] = field(default_factory=list)  # every optimizer step run in this call


def _param_groups(params: list[tuple[str, nn.Parameter]], weight_decay: float) -> list[dict]:
    """AdamW groups: decay on weight matrices only (not biases, norms, embeddings)."""
    decay = [p for n, p in params if p.ndim >= 2 and "embed" not in n]
    rest = [p for n, p in params if not (p.ndim >= 2 and "embed" not in n)]
    return [{"params": decay, "weight_decay": weight_decay}, {"params": rest, "weight_decay": 0.0}]


class Trainer:
    """Built top-down, in the order a training script reads (nanoGPT's train.py, openpi's scripts/train.py): the
    data, then the policy, then the optimizer, then the data-parallel wrapper; `train` runs the loop."""

    def __init__(self, data: "str | os.PathLike | list", out: str | os.PathLike, config: TrainConfig,
                 split: str = "none", features: str = "auto", device: str = "auto", init: str | None = None,
                 model_overrides: dict | None = None, progress: bool = True, tensorboard: bool = False,
                 init_pi0: str | None = None) -> None:
        self.cfg, self.out, self.progress = config, Path(out), progress
        if init and init_pi0:
            raise ValueError("--init and --init-pi0 exclude each other (one starting point)")
        if model_overrides and model_overrides.get("tokenizer", "byte") != "byte":
            tok = os.path.abspath(model_overrides["tokenizer"])  # one embedding row per tokenizer id
            model_overrides = {"vocab_size": SentencePieceTokenizer(tok).vocab_size, **model_overrides,
                               "tokenizer": tok}
        self.model_overrides = dict(model_overrides or {})
        self.init = os.path.abspath(init) if init else None
        self.init_pi0 = os.path.abspath(init_pi0) if init_pi0 else None
        self.dist = distributed.setup(device)
        self.build_data(data, split, features, init)
        self.build_policy(init_pi0)
        self.build_optimizer()
        self.module: nn.Module = self._loss_module
        if self.dist.enabled and not self.fsdp:  # after the optimizer, as nanoGPT wraps its model
            dev = self.dist.device
            self.module = nn.parallel.DistributedDataParallel(
                self._loss_module, device_ids=[dev.index] if dev.type == "cuda" else None,
                find_unused_parameters=True)  # the last layer's context-expert outputs feed nothing
        if self.dist.main:
            self._log_setup()
        self.tensorboard = curve.TensorBoard(self.out / "tensorboard") if tensorboard and self.dist.main else None
        self.step = 0
        self.history: list[dict] = []
        self._window = [0.0, 0]  # loss sum and count since the last loss row
        self._window_dims = [0.0] * self.model_config.action_dim  # per-action-dim loss sums since the last row
        self._window_aux = {k: 0.0 for k, w in config.aux_weights.items() if w} if self.aux is not None else {}
        self._elapsed = 0.0

    # ---- building ------------------------------------------------------------------------------------------
    def build_data(self, data: "str | os.PathLike | list", split: str, features: str, init: str | None) -> None:
        """train/data.py's dataset, split, model config, stats and samplers (and --init's weights for build_policy)."""
        d = load_training_data(data, split, features, self.cfg, self.model_overrides, init)
        self.reader, self.split, self.train_episodes, self.val_episodes = (d.reader, d.split, d.train_episodes,
                                                                           d.val_episodes)
        self.model_config, self._init_policy, self.store, self.stats = d.model_config, d.init_policy, d.store, d.stats
        self.sampler, self.val_sampler = d.sampler, d.val_sampler
        self._val_batches: list | None = None  # validate()'s collated samples, built at its first call

    def build_policy(self, init_pi0: str | None) -> None:
        """The policy on the device in training mode: --init's weights, or random at the recipe's seed (pi0's
        imported over them with --init-pi0); LoRA on the action expert; the training-only heads; FSDP's shards."""
        config, mcfg, dev = self.cfg, self.model_config, self.dist.device
        self.pi0_report = None
        if self._init_policy is not None:
            policy, self._init_policy = self._init_policy, None
            policy.set_norm_stats(self.stats)
        else:
            policy = build_policy(mcfg, self.stats, device="cpu", seed=config.seed)
            if init_pi0:
                from ..model.pi0 import import_pi0

                self.pi0_report = import_pi0(policy, init_pi0)
                if self.dist.main:
                    log.info("%s", self.pi0_report.table())
        # the process's torch RNG drives LoRA init and the flow-matching noise/time draws: seed it per rank
        torch.manual_seed(config.seed * 1_000_003 + self.dist.rank)
        self.lora_layers = apply_lora(action_expert(policy), config.lora_rank, config.lora_alpha) \
            if config.lora_rank else []
        self.policy = policy.to(dev).train()
        self.aux = None
        if any(config.aux_weights.values()):  # training-only heads on simulator labels (train/aux.py)
            if config.fsdp:
                raise ValueError("--aux-* with --fsdp is not supported (the heads are not sharded)")
            with torch.random.fork_rng(devices=[]):  # the heads' init must not move the run's RNG streams
                torch.manual_seed(config.seed + 104729)
                self.aux = AuxHeads(mcfg.context.width, mcfg.action.width, self.policy.vision.grid).to(dev).train()
        self._loss_module = LossModule(self.policy, self.aux, config.aux_weights)
        self.fsdp = config.fsdp and self.dist.enabled
        if config.fsdp and not self.dist.enabled:
            log.warning("--fsdp with one process: nothing to shard, training as usual")
        if self.fsdp:
            if config.ema_decay:
                raise ValueError("--fsdp with --ema is not supported (the EMA shadow would need sharding too)")
            from . import fsdp

            fsdp.shard(self._loss_module, self.policy, bf16=self._bf16())

    def build_optimizer(self) -> None:
        """AdamW over the trainable parameters (the aux heads' too; no decay on biases, norms, embeddings) and the
        EMA shadow of the policy's."""
        config, dev = self.cfg, self.dist.device
        named = [(n, p) for n, p in self.policy.named_parameters() if p.requires_grad]
        named += [(f"aux.{n}", p) for n, p in (self.aux.named_parameters() if self.aux is not None else ())]
        self.params = [p for _, p in named]
        fused = dev.type == "cuda" and not self.fsdp
        groups = _param_groups(named, config.weight_decay)
        self.opt = torch.optim.AdamW(groups, lr=config.lr, betas=config.betas, eps=config.eps, fused=fused or None)
        self.ema = EMA(self.policy, config.ema_decay) if config.ema_decay else None

    def _log_setup(self) -> None:
        config, mcfg = self.cfg, self.model_config
        rec = self.split.describe(self.reader.tasks)
        log.info("%s: %d episodes, %d tasks (cameras %s, state %d, actions %d); split %s: %d seen tasks / %d "
                 "episodes train, %d unseen tasks held out", self.reader.path, len(self.reader.episodes),
                 len(self.reader.tasks), ",".join(self.reader.cameras), mcfg.state_dim, mcfg.action_dim,
                 self.split.name, len(rec["seen_tasks"]), len(self.train_episodes), len(rec["unseen_tasks"]))
        if config.val_episodes:
            log.info("validation: %d episodes of %d tasks (last %d per task), %d samples every %d steps",
                     len(self.val_episodes), len({self.reader.episodes[i].task for i in self.val_episodes}),
                     config.val_episodes, config.val_samples, config.val_every or config.save_every)
            if not self.val_episodes:
                log.warning("--val-episodes %d: no task has %d episodes to spare: no validation loss",
                            config.val_episodes, config.val_episodes + 2)
        if self.sampler.single_episode_tasks:
            log.warning("%d task(s) have a single training episode: their demo is the episode itself (%s)",
                        len(self.sampler.single_episode_tasks), "; ".join(self.sampler.single_episode_tasks[:3]))
        log.info("model %s: %.2fM trainable parameters%s; %d samples per step per process, %d process(es), %s",
                 mcfg.preset,
                 sum(p.numel() for p in self.params) / 1e6,
                 f" (LoRA rank {config.lora_rank} on {len(self.lora_layers)} action-expert layers)"
                 if self.lora_layers else "", config.batch_size * config.grad_accum, self.dist.world,
                 self.dist.device)
        if self.lora_layers and not (self.init or self.init_pi0):
            log.warning("LoRA on a randomly initialized action expert (no --init / --init-pi0): its base weights "
                        "stay random")

    # ---- records ---------------------------------------------------------------------------------------------
    def split_record(self) -> dict:
        rec = self.split.describe(self.reader.tasks)
        seen = set(self.train_episodes)
        rec.update(dataset=" + ".join(os.path.abspath(p) for p in self.reader.paths), features=self.reader.features.to_dict(),
                   train_episodes=len(seen), held_out_episodes=len(self.reader.episodes) - len(seen),
                   validation_episodes=list(self.val_episodes),
                   single_episode_tasks=self.sampler.single_episode_tasks)
        return rec

    def _servable_policy(self, values: dict | None = None) -> ContextFlowPolicy:
        """A plain policy (LoRA merged, EMA weights when on) on the meta device with the real tensors assigned.
        `values`: the full state dict gathered from FSDP shards."""
        if self.ema is not None:
            values = self.ema.values(self.policy)
        state = {k: v.detach().to("cpu") for k, v in merged_state_dict(self.policy, values).items()}
        with torch.device("meta"):
            plain = ContextFlowPolicy(self.model_config, self.stats)
        plain.load_state_dict(state, strict=True, assign=True)
        return plain

    def save(self) -> Path:
        """Write checkpoints/step_N (all ranks take part: each writes its RNG) and refresh out/'s servable files."""
        d, step = self.dist, self.step
        gathered, module, opt = None, self.policy, self.opt
        if self.fsdp:  # every rank takes part in the gather; rank 0 gets the full tensors
            from . import fsdp

            gathered, opt_state = fsdp.gather(self._loss_module, self.opt)
            module, opt = fsdp.Gathered(gathered), fsdp.Gathered(opt_state)
        else:
            checksum = float(sum(p.detach().double().sum() for p in self.params))
            if not distributed.same_on_all(d, checksum):
                raise RuntimeError(f"step {step}: the {d.world} processes hold different weights (DDP out of sync)")
        final = self.out / "checkpoints" / f"step_{step:06d}"
        tmp = self.out / "checkpoints" / f".step_{step:06d}.tmp"
        with torch.random.fork_rng(devices=[]):
            if d.main:
                shutil.rmtree(tmp, ignore_errors=True)
                (tmp / "train_state").mkdir(parents=True)
            distributed.barrier(d)
            from .state import _save_tensors

            _save_tensors(rng_state(), tmp / "train_state" / f"rng_rank{d.rank}.safetensors")
            distributed.barrier(d)
            if d.main:
                save_checkpoint(self._servable_policy(gathered), tmp)
                (tmp / SPLIT_FILE).write_text(json.dumps(self.split_record(), indent=1))
                (tmp / "train_config.json").write_text(json.dumps(
                    {"train": self.cfg.to_dict(), "model_preset": self.model_config.preset,
                     "model_overrides": self.model_overrides, "init": self.init, "init_pi0": self.init_pi0,
                     "features": self.reader.features.to_dict(), "dataset": dataset_record(self.reader),
                     "world_size": d.world, "lora_layers": self.lora_layers}, indent=1))
                info = {"step": step, "history": self.history, "window": self._window,
                        "window_dims": self._window_dims, "elapsed_s": self._elapsed}
                save_train_state(tmp, self._state_module(module), opt, self.ema, info, d.rank, d.world, [])
                shutil.rmtree(final, ignore_errors=True)
                os.replace(tmp, final)
                for name in SERVABLE + ((TOKENIZER,) if (final / TOKENIZER).is_file() else ()):
                    shutil.copyfile(final / name, self.out / f".{name}.tmp")
                    os.replace(self.out / f".{name}.tmp", self.out / name)
                write_latest(self.out, final, step)
                self._write_curve()
                self._prune()
            distributed.barrier(d)
        return final

    def _state_module(self, module: nn.Module) -> nn.Module:
        """What the training state's weights hold: the policy, and the aux heads beside it when they train."""
        return module if self.aux is None else self._loss_module

    def _prune(self) -> None:
        keep = self.cfg.keep_checkpoints
        if keep <= 0:
            return
        folders = sorted(p for p in (self.out / "checkpoints").glob("step_*") if p.is_dir())
        for p in folders[:-keep]:
            shutil.rmtree(p, ignore_errors=True)

    def _write_curve(self) -> None:
        curve.write_csv(self.history, self.out / "loss.csv")
        try:
            curve.write_png(self.history, self.out / "loss.png",
                            f"{self.model_config.preset} on {' + '.join(Path(p).name for p in self.reader.paths)}")
        except Exception as exc:  # a plot must never cost a training run
            log.warning("loss.png not written: %s", exc)

    def resume(self, folder: Path | None = None) -> int:
        """Continue from `folder` (default: out/latest.json). -> the step it resumes at."""
        folder = folder or latest_step_folder(self.out)
        if folder is None:
            raise FileNotFoundError(f"{self.out / 'latest.json'}: missing (no checkpoint to resume in {self.out})")
        read_state_info(folder)
        module, opt = self.policy, self.opt
        if self.fsdp:
            from . import fsdp

            module, opt = fsdp.ShardedModule(self._loss_module), fsdp.ShardedOptimizer(self._loss_module, self.opt)
        info, rng_ok = load_train_state(folder, self._state_module(module), opt, self.ema, self.dist.rank,
                                        self.dist.world)
        if not rng_ok:
            log.warning("resuming with %d processes from a run with %d: RNG streams start fresh (not bit-exact)",
                        self.dist.world, info.get("world_size"))
        self.step = int(info["step"])
        self.history = list(info.get("history", []))
        self._window = list(info.get("window", [0.0, 0]))
        self._window_dims = list(info.get("window_dims", [0.0] * self.model_config.action_dim))
        self._elapsed = float(info.get("elapsed_s", 0.0))
        return self.step

    # ---- the loop -------------------------------------------------------------------------------------------
    def _bf16(self) -> bool:
        prec = self.cfg.precision
        return prec == "bf16" or (prec == "auto" and self.dist.device.type == "cuda")

    def _autocast(self):
        return torch.autocast(self.dist.device.type, dtype=torch.bfloat16) if self._bf16() else contextlib.nullcontext()

    def _loader(self, start: int, stop: int):
        cfg = self.cfg
        data = MicroBatches(self.sampler, self.policy.collator, cfg.batch_size, self.dist.rank, self.dist.world)
        ids = range(start * cfg.grad_accum, stop * cfg.grad_accum)
        if cfg.workers == 0:
            return (data[n] for n in ids)
        # its own generator: a DataLoader otherwise draws worker seeds from the global RNG (the loss's noise)
        return iter(torch.utils.data.DataLoader(data, batch_size=None, sampler=ids, num_workers=cfg.workers,
                                                prefetch_factor=2, generator=torch.Generator().manual_seed(0)))

    def validate(self) -> dict[str, float]:
        """Loss on the fixed validation samples (the same frames, demos, flow noise and times every call; the
        training RNG is left as it was). -> {"val_loss", "val_loss_d0", ...}; {} without validation episodes."""
        if self.val_sampler is None:
            return {}
        cfg, dev = self.cfg, self.dist.device
        if self._val_batches is None:  # the samples are fixed: read and collate them once per run
            data = MicroBatches(self.val_sampler, self.policy.collator, cfg.batch_size, 0, 1)
            self._val_batches = [data[n] for n in range(max(1, math.ceil(cfg.val_samples / cfg.batch_size)))]
        n_batches = len(self._val_batches)
        total, dims = 0.0, torch.zeros(self.model_config.pad_dim)
        with torch.random.fork_rng(devices=[dev] if dev.type == "cuda" else []), torch.no_grad():
            torch.manual_seed(cfg.seed + 7919)
            for batch in self._val_batches:
                with self._autocast():
                    if self.fsdp:  # through the FSDP root, on every rank (its all-gathers need them all)
                        out = {"loss": self.module(batch.to(dev)), "loss_dims": self._loss_module.last_dims}
                    else:
                        batch = batch.train if isinstance(batch, LabeledBatch) else batch
                        out = self.policy.compute_loss(batch.to(dev))
                total += float(out["loss"]) / n_batches
                dims += out["loss_dims"].float().cpu() / n_batches
        return {"val_loss": total, **{f"val_loss_d{i}": float(v) for i, v in
                                      enumerate(dims[: self.model_config.action_dim])}}

    def _validation_due(self, stop: int) -> bool:
        every = self.cfg.val_every or self.cfg.save_every
        return self.val_sampler is not None and (self.step % every == 0 or self.step == stop)

    def train(self, stop_at: int | None = None) -> RunResult:
        """Optimizer steps from self.step up to cfg.steps (or `stop_at`), saving every cfg.save_every."""
        cfg, d = self.cfg, self.dist
        stop = min(cfg.steps, stop_at if stop_at is not None else cfg.steps)
        self.out.mkdir(parents=True, exist_ok=True)
        if d.main:
            (self.out / SPLIT_FILE).write_text(json.dumps(self.split_record(), indent=1))
        result = RunResult(self.out, self.step)
        if self.step >= stop:
            return result
        batches = self._loader(self.step, stop)
        per_step = cfg.batch_size * cfg.grad_accum * d.world
        bar = None
        if self.progress and d.main:
            from tqdm import tqdm

            bar = tqdm(total=stop, initial=self.step, unit="step", dynamic_ncols=True, desc="train")
        ddp = isinstance(self.module, nn.parallel.DistributedDataParallel)
        while self.step < stop:
            t0 = time.perf_counter()
            lr = cosine_lr(self.step, cfg.lr, cfg.min_lr, cfg.warmup_steps, cfg.steps)
            for g in self.opt.param_groups:
                g["lr"] = lr
            total = torch.zeros((), device=d.device)
            dims = torch.zeros(self.model_config.pad_dim, device=d.device)
            for micro in range(cfg.grad_accum):
                batch = next(batches).to(d.device)
                sync = contextlib.nullcontext() if (not ddp or micro == cfg.grad_accum - 1) else self.module.no_sync()
                with sync:
                    with self._autocast():
                        loss = self.module(batch) / cfg.grad_accum
                    loss.backward()
                last = self._loss_module.last_aux.get("action") if self._window_aux else None  # action loss alone
                total += loss.detach().float() if last is None else last.float() / cfg.grad_accum
                dims += self._loss_module.last_dims.float() / cfg.grad_accum
                for k in self._window_aux:
                    self._window_aux[k] += float(self._loss_module.last_aux[k]) / cfg.grad_accum
            if cfg.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(self.params, cfg.grad_clip)
            self.opt.step()
            self.opt.zero_grad(set_to_none=True)
            if self.ema is not None:
                self.ema.update(self.policy)
            value = distributed.mean(d, total)
            if not math.isfinite(value):
                raise FloatingPointError(f"step {self.step}: loss is {value}")
            self.step += 1
            dt = time.perf_counter() - t0
            self._elapsed += dt
            result.step_losses.append(value)
            self._window[0] += value
            self._window[1] += 1
            for i, v in enumerate(dims[: len(self._window_dims)].tolist()):  # this rank's; the mean is for loss
                self._window_dims[i] += v
            val = self.validate() if (d.main or self.fsdp) and self._validation_due(stop) else {}
            if self.step % cfg.log_every == 0 or self.step == stop or val:
                n = self._window[1]
                self.history.append({"step": self.step, "loss": self._window[0] / n, "lr": lr,
                                     "samples_per_s": per_step / dt, "elapsed_s": self._elapsed,
                                     **{f"loss_d{i}": v / n for i, v in enumerate(self._window_dims)},
                                     **{f"aux_{k}": v / n for k, v in self._window_aux.items()}, **val})
                self._window = [0.0, 0]
                self._window_dims = [0.0] * len(self._window_dims)
                self._window_aux = dict.fromkeys(self._window_aux, 0.0)
                if self.tensorboard is not None:
                    self.tensorboard.write(self.history[-1])
            if bar is not None:
                bar.set_postfix(loss=f"{value:.4f}", lr=f"{lr:.2e}", sps=f"{per_step / dt:.1f}")
                bar.update(1)
            if self.step % cfg.save_every == 0 or self.step == stop:
                self.save()
        if bar is not None:
            bar.close()
        result.step, result.history = self.step, list(self.history)
        return result

    def close(self) -> None:
        if self.tensorboard is not None:
            self.tensorboard.close()
        distributed.teardown(self.dist)
