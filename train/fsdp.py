"""FSDP for presets whose training state does not fit one device per replica (`paper`: ~34 GB of AdamW state).

`contextflow-train --fsdp` under torchrun: PyTorch's `fully_shard` (FSDP2) shards every parameter, its gradient and
its AdamW moments over the processes. Units (one all-gather / reduce-scatter each): every ViT block, every
compressor, and per expert layer its q, k, v, o projections and its MLP (the joint attention calls those directly,
never an expert layer's own forward); the rest (norms, embeddings, the action head) belongs to the root, the
trainer's loss module. On CUDA with bf16 precision the unsharded parameters are bf16 and gradients are reduced in
fp32 (MixedPrecisionPolicy); the sharded master weights and the optimizer stay fp32.

Checkpoints stay what DDP writes: the servable folder and train_state/ hold full (unsharded) tensors, gathered on
rank 0 (`gather`); the optimizer state keeps the plain AdamW layout (parameter index -> moments), so a run saved
under FSDP resumes under FSDP (`ShardedModule` / `ShardedOptimizer` scatter it back) or without it.
"""

from __future__ import annotations

import warnings

import torch
import torch.distributed as dist
from torch import nn
from torch.distributed.checkpoint.state_dict import (StateDictOptions, get_model_state_dict,
                                                     get_optimizer_state_dict, set_model_state_dict,
                                                     set_optimizer_state_dict)
from torch.distributed.fsdp import MixedPrecisionPolicy, fully_shard

ROOT_PREFIX = "policy."  # the loss module (the FSDP root) holds the policy under this name


def units(policy: nn.Module) -> list[nn.Module]:
    """The modules sharded as one unit each, in forward order (bottom-up before the root)."""
    out: list[nn.Module] = list(policy.vision.blocks)
    out += policy.demo_encoder.shard_units()
    for expert in policy.transformer.experts:
        for layer in expert.layers:
            out += [layer.q, layer.k, layer.v, layer.o, layer.mlp]
    return out


def shard(root: nn.Module, policy: nn.Module, bf16: bool) -> None:
    """Broadcast rank 0's weights (per-rank LoRA init must not mix), then fully_shard the units and the root."""
    with torch.no_grad():
        for t in list(root.parameters()) + list(root.buffers()):
            dist.broadcast(t.data, src=0)
    mp = MixedPrecisionPolicy(param_dtype=torch.bfloat16, reduce_dtype=torch.float32) if bf16 \
        else MixedPrecisionPolicy()
    # FSDP warns when a unit returns a view (a compressor's reshaped output): only in-place ops on it would lose
    # the backward hook, and the model does none on unit outputs
    warnings.filterwarnings("ignore", message="FSDP2-wrapped module .* returned a view tensor")
    for unit in units(policy):
        fully_shard(unit, mp_policy=mp)
    fully_shard(root, mp_policy=mp)


def _pid_names(root: nn.Module, opt: torch.optim.Optimizer) -> list[str]:
    """Optimizer parameter index -> policy-level name (the order of opt.param_groups)."""
    names = {id(p): n.removeprefix(ROOT_PREFIX) for n, p in root.named_parameters()}
    return [names[id(p)] for g in opt.param_groups for p in g["params"]]


def gather(root: nn.Module, opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict]:
    """Full model and optimizer state on rank 0 (CPU), empty dicts elsewhere; every rank must call it.
    -> (policy state dict, optimizer state dict in torch's index layout)."""
    options = StateDictOptions(full_state_dict=True, cpu_offload=True)
    model = get_model_state_dict(root, options=options)
    optim = get_optimizer_state_dict(root, opt, options=options)
    if not model:
        return {}, {}
    model = {k.removeprefix(ROOT_PREFIX): v for k, v in model.items()}
    index = {name: i for i, name in enumerate(_pid_names(root, opt))}
    state = {index[k.removeprefix(ROOT_PREFIX)]: v for k, v in optim["state"].items()}
    groups = [{**g, "params": [index[k.removeprefix(ROOT_PREFIX)] for k in g["params"]]}
              for g in optim["param_groups"]]
    return model, {"state": state, "param_groups": groups}


class Gathered:
    """A gathered state dict in the shape train/state.py writes (`state_dict()`)."""

    def __init__(self, state: dict) -> None:
        self._state = state

    def state_dict(self) -> dict:
        return self._state


class ShardedModule:
    """`load_state_dict(full policy state)` for train/state.py: scatters it into the sharded root."""

    def __init__(self, root: nn.Module) -> None:
        self.root = root

    def load_state_dict(self, state: dict[str, torch.Tensor], strict: bool = True) -> None:
        set_model_state_dict(self.root, {ROOT_PREFIX + k: v for k, v in state.items()},
                             options=StateDictOptions(full_state_dict=True, strict=strict))


class ShardedOptimizer:
    """`load_state_dict(full optimizer state, index layout)` for train/state.py."""

    def __init__(self, root: nn.Module, opt: torch.optim.Optimizer) -> None:
        self.root, self.opt = root, opt

    def load_state_dict(self, state: dict) -> None:
        names = [ROOT_PREFIX + n for n in _pid_names(self.root, self.opt)]
        full = {"state": {names[int(i)]: v for i, v in state["state"].items()},
                "param_groups": [{**g, "params": [names[int(i)] for i in g["params"]]} for g in state["param_groups"]]}
        # strict=False: parameters that never got a gradient (the last context layer's q/o/MLP feed nothing) have
        # no AdamW state, under FSDP as without it
        set_optimizer_state_dict(self.root, self.opt, full,
                                 options=StateDictOptions(full_state_dict=True, strict=False))
