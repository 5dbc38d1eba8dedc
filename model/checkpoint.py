"""Checkpoints: a folder with model.safetensors (weights), config.json (ModelConfig, the robot's layout included:
robots/layout.py; absent from an old one, LIBERO's), norm_stats.json, tokenizer.model when the model uses a
SentencePiece tokenizer (config.json then names it relative to the folder), and optionally sampling.json (how it
samples, model/sampling.py; absent: as config.json says).

Never pickle: weights go through safetensors, the rest is JSON. Loading builds the model on the meta device
and assigns the stored tensors, so a paper-size checkpoint is never initialized twice. Each stored tensor is first
copied into an allocation of its own: safetensors hands out views at the file's byte offsets, which need not be
64-byte aligned, and CPU kernels round differently on unaligned data, so a policy computing on those views would
not reproduce the saved one bit for bit (issue 22). The copy is made one tensor at a time from the memory-mapped
file, so the peak is one copy of the weights plus page cache.
"""

from __future__ import annotations

import json
import os
import shutil
from typing import Any

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file

from .config import ModelConfig
from .normalize import NormStats
from .policy import ContextFlowPolicy, build_policy
from .sampling import SamplingConfig, load_sampling, save_sampling

WEIGHTS, CONFIG, NORM_STATS, TOKENIZER = "model.safetensors", "config.json", "norm_stats.json", "tokenizer.model"


class CheckpointError(ValueError):
    """A checkpoint folder that cannot be loaded; the message names the file and what is wrong."""


class MissingCheckpointFile(CheckpointError, FileNotFoundError):
    pass


def save_checkpoint(policy: ContextFlowPolicy, path: str | os.PathLike) -> None:
    path = os.fspath(path)
    os.makedirs(path, exist_ok=True)
    tensors = {k: v.detach().to("cpu").contiguous() for k, v in policy.state_dict().items()}
    # write to temporary names, then rename: a crash never leaves a folder that looks complete but is not
    config = policy.config
    names = (WEIGHTS, CONFIG, NORM_STATS) + ((TOKENIZER,) if config.tokenizer != "byte" else ())
    tmp = {name: os.path.join(path, f".{name}.tmp") for name in names}
    if config.tokenizer != "byte":  # the SentencePiece model travels with the weights its ids index
        shutil.copyfile(config.tokenizer, tmp[TOKENIZER])
        config = config.replace(tokenizer=TOKENIZER)
    save_file(tensors, tmp[WEIGHTS], metadata={"format": "pt", "preset": config.preset})
    with open(tmp[CONFIG], "w") as f:
        f.write(config.to_json())
    policy.norm_stats.save(tmp[NORM_STATS])
    for name, t in tmp.items():
        os.replace(t, os.path.join(path, name))
    if policy.sampling != SamplingConfig.of_model(policy.config):  # settings its config.json does not hold
        save_sampling(policy.sampling, path)


def load_checkpoint(path: str | os.PathLike, device: str | torch.device = "cpu",
                    dtype: torch.dtype | None = None) -> ContextFlowPolicy:
    path = os.fspath(path)
    if not os.path.isdir(path):
        raise MissingCheckpointFile(f"checkpoint: folder not found: {path}")
    missing = [n for n in (WEIGHTS, CONFIG, NORM_STATS) if not os.path.isfile(os.path.join(path, n))]
    if missing:
        raise MissingCheckpointFile(f"checkpoint {path}: missing {', '.join(missing)} "
                                    f"(a checkpoint folder holds {WEIGHTS}, {CONFIG} and {NORM_STATS})")
    # the stored map too: an older config.json also holds sampling knobs (model/sampling.py MOVED_TO_SAMPLING)
    stored, config = _read(path, CONFIG, lambda f: (d := json.load(f), ModelConfig.from_dict(d)))
    if config.tokenizer != "byte":
        tok = os.path.join(path, config.tokenizer)  # relative to the folder (an absolute path stays as it is)
        if not os.path.isfile(tok):
            raise MissingCheckpointFile(f"checkpoint {path}: missing the tokenizer {tok} that {CONFIG} names")
        config = config.replace(tokenizer=os.path.abspath(tok))
    stats = _read(path, NORM_STATS, lambda f: NormStats.from_dict(json.load(f)))
    try:
        sampling = load_sampling(path, config, stored)
    except ValueError as e:
        raise CheckpointError(f"checkpoint: {e}") from e
    weights_path = os.path.join(path, WEIGHTS)
    try:
        tensors = _read_weights(weights_path, device)
    except (SafetensorError, OSError, ValueError) as e:
        raise CheckpointError(f"checkpoint: cannot read {weights_path}: {e}") from e
    try:
        with torch.device("meta"):
            policy = ContextFlowPolicy(config, stats)
    except ValueError as e:
        name = TOKENIZER if str(e).startswith("tokenizer") else NORM_STATS
        raise CheckpointError(f"checkpoint {os.path.join(path, name)}: {e}") from e
    want = {k: tuple(v.shape) for k, v in policy.state_dict().items()}
    have = {k: tuple(v.shape) for k, v in tensors.items()}
    problems = [f"missing {k}" for k in sorted(set(want) - set(have))][:5]
    problems += [f"unexpected {k}" for k in sorted(set(have) - set(want))][:5]
    problems += [f"{k}: stored {have[k]} but config wants {want[k]}"
                 for k in sorted(set(want) & set(have)) if want[k] != have[k]][:5]
    if problems:
        raise CheckpointError(f"checkpoint {path}: {WEIGHTS} does not match {CONFIG} (preset "
                              f"{config.preset!r}): " + "; ".join(problems))
    policy.load_state_dict(tensors, strict=True, assign=True)
    try:
        policy.set_sampling(sampling)
    except ValueError as e:
        raise CheckpointError(f"checkpoint {path}: {e}") from e
    policy = policy.to(device=device, dtype=dtype) if dtype is not None else policy.to(device)
    return policy.eval()


def _read_weights(path: str, device: str | torch.device) -> dict[str, torch.Tensor]:
    """Every tensor of a safetensors file in its own (allocator-aligned) storage on `device`."""
    with safe_open(path, framework="pt", device=str(device)) as f:
        return {k: f.get_tensor(k).clone(memory_format=torch.contiguous_format) for k in f.keys()}


def _read(folder: str, name: str, parse):  # noqa: ANN001, ANN202 - tiny local helper
    p = os.path.join(folder, name)
    try:
        with open(p) as f:
            return parse(f)
    except (ValueError, TypeError, KeyError) as e:
        raise CheckpointError(f"checkpoint: invalid {p}: {e}") from e


def extend_policy(policy: ContextFlowPolicy, seed: int = 0, drop: tuple[str, ...] = (),
                  **changes: Any) -> ContextFlowPolicy:
    """The policy under a config with `changes` that add layers (e.g. a conv stem beside the patch map): its weights carried over,
    the new layers at their initialization (seeded). Refused when a change would drop or reshape a weight, except
    weights under the `drop` prefixes (the demo encoder, for an ablation's encoder started beside trained weights)."""
    config = policy.config.replace(**changes)
    new = build_policy(config, policy.norm_stats, device=policy.device, seed=seed)
    old, want = policy.state_dict(), new.state_dict()
    old = {k: v for k, v in old.items() if k in want or not k.startswith(drop)}  # drop=(): every weight stays
    problems = [f"drops {k}" for k in sorted(set(old) - set(want))][:5]
    problems += [f"reshapes {k}" for k in sorted(set(old) & set(want)) if old[k].shape != want[k].shape][:5]
    if problems:
        raise ValueError(f"extend_policy {changes}: not an extension of {policy.config.preset!r}: " + "; ".join(problems))
    new.load_state_dict({**want, **old}, strict=True)
    return new.to(dtype=policy.dtype).train(policy.training)
