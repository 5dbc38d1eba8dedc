"""Training recipes: every training hyperparameter in one dataclass, the recipes as plain data.

- `paper`: the paper's recipe (Sec. 4 / Supp. S1): AdamW, cosine with warmup (peak 2.5e-5, floor 2.5e-6,
  1,000 warmup steps), batch 32, 20k steps, LoRA rank 32 / alpha 32 on the action expert (the paper starts it
  from pi0's weights: --init-pi0; without it, from whatever --init gives), bf16 autocast on GPU. 1.95 B parameters,
  1.65 B of them trainable with LoRA: ~27 GiB of fp32 weights, gradients and AdamW moments before activations,
  so several processes shard them with --fsdp rather than replicate them.
- `cpu`: the `cpu` model on a 2-core CPU (wall times: docs/RESULTS.md): higher rates for a small model trained
  from scratch, no LoRA (a randomly initialized action expert must train in full), 4 samples share each demo (the
  demo's images dominate the step time).
- `cpu_conv`: the `cpu` recipe for the `cpu_conv` model (a convolutional stem under the same ViT).
- `tiny`: the `tiny` model, for tests and smoke runs.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from typing import Any

from ..model.config import drop_retired

# TrainConfig fields of levers that did not pay (model/config.py RETIRED_AT), each with the value at which it did
# nothing (cue_teacher: its default, which every run without object cues recorded); a train_config.json holding
# another value is refused.
RETIRED_TRAIN_FIELDS = {
    "frame_shift": 0.0,  # metres: each demo group's hand xyz moved by one random offset
    "cue_teacher": 0.5,  # object cues: share of labelled samples fed the label instead of the estimate
    "cue_lr_scale": 1.0,  # object cues: the cue channel's learning rate over the rest's
    "cue_blind": 0.0,  # object cues: share of taught samples whose action tokens do not see the scene
}


@dataclass(frozen=True)
class TrainConfig:
    recipe: str = "custom"
    model: str = "cpu"  # model preset (model/config.py)
    steps: int = 2000  # optimizer steps
    batch_size: int = 16  # samples per process per micro-step
    grad_accum: int = 1  # micro-steps per optimizer step
    lr: float = 3e-4  # peak
    min_lr: float = 3e-5  # cosine floor
    warmup_steps: int = 100
    weight_decay: float = 1e-4
    betas: tuple[float, float] = (0.9, 0.95)
    eps: float = 1e-8
    grad_clip: float = 1.0  # max global grad norm; 0 disables
    lora_rank: int = 0  # LoRA on the action expert; 0: train it in full
    lora_alpha: float = 32.0
    ema_decay: float = 0.0  # 0: no EMA; else checkpoints hold the EMA weights
    samples_per_demo: int = 1  # consecutive samples sharing one demo (encoded once per batch)
    prompt_dropout: float = 0.0  # fraction of demo groups trained with an empty prompt (the demo must tell the task)
    shift: int = 0  # image augmentation: random crop offset up to +-shift pixels (train/sampler.py); 0: off
    hold_last: bool = False  # supervise chunk rows past an episode's end with its held last action (else masked)
    aux_pos: float = 0.0  # loss weights of the training-only heads on simulator labels (train/aux.py); 0: off
    aux_role: float = 0.0
    aux_objectness: float = 0.0
    precision: str = "auto"  # "auto" (bf16 autocast on CUDA, fp32 on CPU) | "fp32" | "bf16"
    fsdp: bool = False  # shard params, grads and AdamW state over processes (train/fsdp.py) instead of DDP
    save_every: int = 500  # steps between checkpoints (and at the end)
    val_episodes: int = 0  # per seen task, its last N episodes are held out of training for the validation loss
    val_every: int = 0  # steps between validation losses (0: at every checkpoint)
    val_samples: int = 64  # fixed validation samples (same frames, demos and flow noise every time)
    keep_checkpoints: int = 3  # step folders kept under checkpoints/ (0: all)
    log_every: int = 10  # steps between loss rows
    seed: int = 0
    workers: int = 0  # data loader processes (0: load in the training process)
    cache_gb: float = 4.0  # decoded episodes and demos kept in memory per process

    def __post_init__(self) -> None:
        def need(ok: bool, what: str) -> None:
            if not ok:
                raise ValueError(f"train config: {what}")

        need(self.steps >= 1 and self.batch_size >= 1 and self.grad_accum >= 1, "steps, batch_size, grad_accum >= 1")
        need(0 < self.min_lr <= self.lr, "need 0 < min_lr <= lr")
        need(self.warmup_steps >= 0 and self.save_every >= 1 and self.log_every >= 1, "bad warmup/save/log steps")
        need(self.lora_rank >= 0 and (0.0 <= self.ema_decay < 1.0), "lora_rank >= 0 and 0 <= ema_decay < 1")
        need(self.precision in ("auto", "fp32", "bf16"), f"precision must be auto, fp32 or bf16, got {self.precision}")
        need(self.samples_per_demo >= 1 and self.workers >= 0, "samples_per_demo >= 1 and workers >= 0")
        need(0.0 <= self.prompt_dropout <= 1.0, f"prompt_dropout must be in [0, 1], got {self.prompt_dropout}")
        need(self.shift >= 0, f"shift must be >= 0 pixels, got {self.shift}")
        need(min(self.aux_weights.values()) >= 0, f"aux loss weights must be >= 0, got {self.aux_weights}")
        need(self.val_episodes >= 0 and self.val_every >= 0 and self.val_samples >= 1,
             "val_episodes >= 0, val_every >= 0, val_samples >= 1")

    @property
    def aux_weights(self) -> dict[str, float]:
        """{aux head name: loss weight} (train/aux.py NAMES)."""
        return {"pos": self.aux_pos, "role": self.aux_role, "objectness": self.aux_objectness}

    def replace(self, **changes: Any) -> "TrainConfig":
        return dataclasses.replace(self, **{k: v for k, v in changes.items() if v is not None})

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "TrainConfig":
        d = drop_retired(d, RETIRED_TRAIN_FIELDS, "TrainConfig")
        if "betas" in d:
            d["betas"] = tuple(d["betas"])
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:  # as ModelConfig.from_dict: a key this code does not know is a run it cannot reproduce
            raise ValueError(f"TrainConfig: unknown keys {unknown}")
        return cls(**d)


RECIPES: dict[str, TrainConfig] = {
    "paper": TrainConfig(recipe="paper", model="paper", steps=20_000, batch_size=32, lr=2.5e-5, min_lr=2.5e-6,
                         warmup_steps=1000, weight_decay=1e-10, lora_rank=32, lora_alpha=32.0, save_every=2000),
    "cpu": TrainConfig(recipe="cpu", model="cpu", steps=2000, batch_size=16, lr=3e-4, min_lr=3e-5,
                       warmup_steps=100, samples_per_demo=4, save_every=500),
    "cpu_conv": TrainConfig(recipe="cpu_conv", model="cpu_conv", steps=2000, batch_size=16, lr=3e-4, min_lr=3e-5,
                            warmup_steps=100, samples_per_demo=4, save_every=500),  # `cpu` on the conv stem
    "tiny": TrainConfig(recipe="tiny", model="tiny", steps=200, batch_size=8, lr=1e-3, min_lr=1e-4,
                        warmup_steps=10, samples_per_demo=2, save_every=100, log_every=5, cache_gb=1.0),
}


def get_recipe(name: str, **overrides: Any) -> TrainConfig:
    if name not in RECIPES:
        raise ValueError(f"unknown recipe {name!r}; known: {sorted(RECIPES)}")
    return RECIPES[name].replace(**overrides)
