"""The trainer: dataset -> split -> stats -> in-context samples -> AdamW steps -> checkpoints the server loads.

Output folder `out/`:
  model.safetensors, config.json, norm_stats.json   the latest servable model (`contextflow-serve --ckpt out`)
  split.json, train_config.json                     the task split and the recipe it was trained with
  loss.csv, loss.png                                the loss curve
  checkpoints/step_NNNNNN/                          every `save_every` steps: the same files + train_state/
  latest.json                                       which step folder `--resume` continues from
  tokenizer.model                                   with a SentencePiece tokenizer (--tokenizer), beside the weights

Starting points: random (the model preset), `init` (a ContextFlow checkpoint's weights) or `init_pi0` (a pi0
checkpoint: SigLIP, the action expert and pi0's projections, model/pi0.py; the context expert and compressors stay
random, as in the paper). `config.fsdp` shards parameters, gradients and optimizer state over the processes
(train/fsdp.py) instead of replicating them (DDP).
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import shutil
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import torch
from torch import nn

from ..datasets import EpisodeReader, EpisodeStore, open_dataset
from ..model import ContextFlowPolicy, build_policy, get_config, load_checkpoint, save_checkpoint
from ..model.checkpoint import TOKENIZER, extend_policy
from ..model.config import ModelConfig
from ..model.cues import ANCHOR_XYZ, CueLabels
from ..model.text import SentencePieceTokenizer
from ..protocol import DemoSpec
from . import curve, distributed
from .aux import AuxHeads, LabeledBatch, collate_labels
from .ema import EMA
from .lora import apply_lora, merged_state_dict
from .recipes import TrainConfig
from .sampler import InContextSampler, collate
from .schedule import cosine_lr
from .split import SPLIT_FILE, TaskSplit, load_split
from .state import (latest_step_folder, load_train_state, read_state_info, rng_state, save_train_state,
                    write_latest)
from .stats import compute_norm_stats

log = logging.getLogger("contextflow.train")
SERVABLE = ("model.safetensors", "config.json", "norm_stats.json", SPLIT_FILE, "train_config.json")


def action_expert(policy: ContextFlowPolicy) -> nn.Module:
    """The action expert's transformer layers (where the paper puts LoRA)."""
    return policy.action_expert


class LossModule(nn.Module):
    """forward(batch) -> scalar loss, so DDP sees a forward call; `last_dims` keeps the per-dim loss and
    `last_aux` the training-only heads' losses (unweighted) when `aux` trains beside the policy: the objective is
    then the action loss plus their weighted sum, and the loss curve's "loss" stays the action loss alone."""

    def __init__(self, policy: ContextFlowPolicy, aux: AuxHeads | None = None,
                 aux_weights: dict[str, float] | None = None, cue_teacher: float = 0.0, cue_blind: float = 0.0) -> None:
        super().__init__()
        self.policy, self.aux, self.cue_teacher, self.cue_blind = policy, aux, cue_teacher, cue_blind
        self.aux_weights = {**(aux_weights or {}), "cue": 1.0}  # the cue estimate's loss: weight 1, its only teacher
        self.last_dims: torch.Tensor | None = None
        self.last_aux: dict[str, torch.Tensor] = {}

    def forward(self, batch) -> torch.Tensor:  # noqa: ANN001 - model.batch.TrainBatch, or LabeledBatch with labels
        if not isinstance(batch, LabeledBatch):
            out = self.policy.compute_loss(batch)
            self.last_dims = out["loss_dims"]
            return out["loss"]
        cues = None
        if self.policy.cues is not None:  # a share of the labelled samples feed the label (model/cues.py)
            pos, valid = batch.labels.pos, batch.labels.pos_valid
            cues = CueLabels(pos, valid, torch.rand(len(valid), device=pos.device) < self.cue_teacher)
            if self.cue_blind:  # drawn only when asked, so runs without it keep their random stream
                cues.blind = cues.teacher & valid & (torch.rand(len(valid), device=pos.device) < self.cue_blind)
        out = self.policy.compute_loss(batch.train, features=self.aux is not None, cues=cues)
        self.last_dims = out["loss_dims"]
        aux = self.aux(out["features"], batch.labels) if self.aux is not None else {}
        if cues is not None:
            aux["cue"] = out["cue_loss"]
        self.last_aux = {"action": out["loss"].detach(), **{k: v.detach() for k, v in aux.items()}}
        return out["loss"] + sum(self.aux_weights[k] * v for k, v in aux.items() if self.aux_weights[k])


class MicroBatches(torch.utils.data.Dataset):
    """Item n = this process's n-th micro-batch: samples ((n * world + rank) * B + b) for b < B, collated (with
    their simulator labels when the sampler reads them)."""

    def __init__(self, sampler: InContextSampler, collator, batch_size: int, rank: int, world: int) -> None:
        self.sampler, self.collator, self.b, self.rank, self.world = sampler, collator, batch_size, rank, world

    def __len__(self) -> int:
        return 1 << 62

    def sample_ids(self, n: int) -> range:
        start = (n * self.world + self.rank) * self.b
        return range(start, start + self.b)

    def __getitem__(self, n: int):
        samples = [self.sampler.sample(k) for k in self.sample_ids(n)]
        batch = collate(samples, self.collator)
        if not self.sampler.labels:
            return batch
        cfg = self.collator.config
        return LabeledBatch(batch, collate_labels([s.labels for s in samples], cfg.cameras, cfg.image_size))


@dataclass
class RunResult:
    out: Path
    step: int
    history: list[dict] = field(default_factory=list)  # loss rows
    step_losses: list[float] = field(default_factory=list)  # every optimizer step run in this call


def select_episodes(reader: EpisodeReader, split: TaskSplit) -> list[int]:
    return [e.index for e in reader.episodes if split.is_seen(e.task)]


def dataset_record(reader: EpisodeReader) -> dict:
    """What the training data's vectors mean, as the checkpoint records it (train_config.json "dataset") and
    contextflow-serve publishes it (metadata "semantics"): per-dim names where the dataset gives them, its fps label
    and robot type."""
    f = reader.features
    return {"fps": reader.fps, "robot_type": reader.robot_type, "state_names": reader.vector_names(f.state),
            "action_names": reader.vector_names(f.actions)}


def hold_out_validation(reader: EpisodeReader, episodes: list[int], per_task: int) -> tuple[list[int], list[int]]:
    """-> (train, validation): each task's last `per_task` episodes validate, when it keeps two to train on (a
    training frame's demo comes from another episode of its task)."""
    by_task: dict[str, list[int]] = {}
    for i in episodes:
        by_task.setdefault(reader.episodes[i].task, []).append(i)
    val = {i for eps in by_task.values() if per_task and len(eps) - per_task >= 2 for i in eps[-per_task:]}
    return [i for i in episodes if i not in val], [i for i in episodes if i in val]


def _extensions(config: ModelConfig, overrides: dict) -> dict:
    """The changes by which model overrides extend an --init checkpoint of `config` (`extend_policy`): object cues,
    the cues' source, the action prior, a conv stem beside a patch map; and the ablations' demo encoders (text_only,
    plain), which replace the trained one (the ablations from the same weights: `DEMO_ENCODER_DROPS`). Other overrides
    of a trained model's shape are not applied to it."""
    changes: dict = {}
    if overrides.get("variant") in ABLATION_VARIANTS and overrides["variant"] != config.variant:
        changes["variant"] = overrides["variant"]
    if overrides.get("object_cues") and not config.object_cues:
        changes["object_cues"] = True
    if overrides.get("cue_readout") and not config.cue_readout:
        changes["cue_readout"] = True
    if overrides.get("cue_source", config.cue_source) != config.cue_source:  # what is fed, not a layer
        changes["cue_source"] = overrides["cue_source"]
    if overrides.get("action_prior", config.action_prior) != config.action_prior:  # what the head is relative to
        changes["action_prior"] = overrides["action_prior"]
    stem = overrides.get("vision_stem")
    if stem is not None and stem != config.vision.stem:
        if (config.vision.stem, stem) != ("patch", "patch_conv"):
            raise ValueError(f"--vision-stem {stem}: --init's checkpoint has the {config.vision.stem!r} stem; a "
                             f"trained stem can only be extended, 'patch' to 'patch_conv'")
        changes["vision"] = replace(config.vision, stem=stem)
    return changes


ABLATION_VARIANTS = ("text_only", "plain")  # demo encoders an --init checkpoint may be switched to
DEMO_ENCODER_DROPS = ("demo_encoder.",)  # the weights such a switch leaves behind (plain's start at their init)
CUE_CHANNEL = ("cues.embed.", "cues.readout.")  # where the object cues enter the action side (model/cues.py)


def _param_groups(params: list[tuple[str, nn.Parameter]], weight_decay: float, cue_lr_scale: float = 1.0) -> list[dict]:
    """AdamW groups: decay on weight matrices only (not biases, norms, embeddings). With cue_lr_scale != 1 the cue
    channel (its embedding, and the readout gain if any) has a group of its own whose `lr_scale` the loop multiplies
    the schedule by; at 1 there are the two groups of older runs, so they resume."""
    own = cue_lr_scale != 1.0
    in_channel = lambda n: own and any(c in n for c in CUE_CHANNEL)  # noqa: E731
    cue = [p for n, p in params if in_channel(n)]
    if own and not cue:
        raise ValueError(f"cue_lr_scale {cue_lr_scale}: the model has no object cues (train with --object-cues)")
    params = [(n, p) for n, p in params if not in_channel(n)]
    decay = [p for n, p in params if p.ndim >= 2 and "embed" not in n]
    rest = [p for n, p in params if not (p.ndim >= 2 and "embed" not in n)]
    groups = [{"params": decay, "weight_decay": weight_decay}, {"params": rest, "weight_decay": 0.0}]
    return groups + ([{"params": cue, "weight_decay": 0.0, "lr_scale": cue_lr_scale}] if cue else [])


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
        if self.model_config.object_cues:
            self._window_aux["cue"] = 0.0
        self._elapsed = 0.0

    # ---- building ------------------------------------------------------------------------------------------
    def build_data(self, data: "str | os.PathLike | list", split: str, features: str, init: str | None) -> None:
        """The dataset and its task split; the model config they fix (the recipe's model preset at the dataset's
        cameras and dims, or --init's checkpoint, checked against them; build_policy starts from its weights);
        normalization stats over the training episodes; the in-context samplers (training, validation)."""
        config = self.cfg
        self.reader = open_dataset(data, features)
        self.split = load_split(split)
        self.split.check(self.reader.tasks)  # on every rank: a rank that raised alone would leave the rest waiting
        self.train_episodes, self.val_episodes = hold_out_validation(
            self.reader, select_episodes(self.reader, self.split), config.val_episodes)
        if not self.train_episodes:
            raise ValueError(f"split {split!r} holds out every task of {data}: nothing to train on "
                             f"(tasks: {self.reader.tasks[:5]}...)")
        state, actions = self.reader.low_dim(self.train_episodes[0])
        self._init_policy = None
        if init:
            self._init_policy = load_checkpoint(init, device="cpu")
            mcfg = self._init_policy.config
            if tuple(mcfg.cameras) != self.reader.cameras or (mcfg.state_dim, mcfg.action_dim) != (
                    state.shape[1], actions.shape[1]):
                raise ValueError(f"--init {init}: cameras {mcfg.cameras}, dims ({mcfg.state_dim}, {mcfg.action_dim})"
                                 f" do not match the dataset's {self.reader.cameras}, "
                                 f"({state.shape[1]}, {actions.shape[1]})")
            changes = _extensions(mcfg, self.model_overrides)
            if changes:  # new layers join the trained weights
                drop = DEMO_ENCODER_DROPS if "variant" in changes else ()
                self._init_policy = extend_policy(self._init_policy, drop=drop, **changes)
                mcfg = self._init_policy.config
        else:
            fields = {k: v for k, v in self.model_overrides.items() if k != "vision_stem"}
            mcfg = get_config(config.model, cameras=self.reader.cameras, state_dim=int(state.shape[1]),
                              action_dim=int(actions.shape[1]), **fields)
            if "vision_stem" in self.model_overrides:
                mcfg = mcfg.replace(vision=replace(mcfg.vision, stem=self.model_overrides["vision_stem"]))
        self.model_config = mcfg
        self.store = EpisodeStore(self.reader, mcfg.image_size, int(config.cache_gb * (1 << 30)))
        self.stats = compute_norm_stats(self.store, self.train_episodes)
        labels = any(config.aux_weights.values()) or mcfg.object_cues  # heads and cues read simulator labels
        spec = DemoSpec(mcfg.demo_frames, mcfg.demo_states, mcfg.demo_actions)
        self.sampler = InContextSampler(self.store, self.train_episodes, mcfg.action_horizon, spec,
                                        seed=config.seed, samples_per_demo=config.samples_per_demo,
                                        prompt_dropout=config.prompt_dropout, hold_last=config.hold_last,
                                        shift=config.shift, labels=labels, frame_shift=config.frame_shift,
                                        state_xyz=ANCHOR_XYZ)
        self.val_sampler = InContextSampler(self.store, self.val_episodes, mcfg.action_horizon, spec,
                                            seed=config.seed + 1, samples_per_demo=config.samples_per_demo,
                                            demo_episodes=self.train_episodes, labels=labels) \
            if self.val_episodes else None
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
        if config.cue_blind and self.policy.cues is None:
            raise ValueError(f"cue_blind {config.cue_blind}: the model has no object cues (train with --object-cues)")
        self._loss_module = LossModule(self.policy, self.aux, config.aux_weights, config.cue_teacher,
                                       config.cue_blind)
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
        groups = _param_groups(named, config.weight_decay, config.cue_lr_scale)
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
                g["lr"] = lr * g.get("lr_scale", 1.0)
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
