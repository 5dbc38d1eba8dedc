"""LoRA for nn.Linear (Hu et al. 2022): y = x W^T + b + (alpha / r) * x A^T B^T, with W frozen, A small random and
B zero (so training starts from the base model exactly).

`merged_state_dict` folds every adapter into its plain weight and drops the adapter keys: a saved checkpoint has
the plain model's keys and loads without any LoRA code.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


class LoRALinear(nn.Module):
    """Stands in for an nn.Linear: keeps its `weight`/`bias` (frozen) under the same names, adds lora_a, lora_b."""

    def __init__(self, base: nn.Linear, rank: int, alpha: float) -> None:
        super().__init__()
        if rank < 1:
            raise ValueError(f"LoRA rank must be >= 1, got {rank}")
        self.in_features, self.out_features = base.in_features, base.out_features
        self.rank, self.alpha, self.scale = rank, alpha, alpha / rank
        self.weight = nn.Parameter(base.weight.detach(), requires_grad=False)
        self.bias = None if base.bias is None else nn.Parameter(base.bias.detach(), requires_grad=False)
        dev, dt = base.weight.device, base.weight.dtype
        self.lora_a = nn.Parameter(torch.empty(rank, self.in_features, device=dev, dtype=dt))
        self.lora_b = nn.Parameter(torch.zeros(self.out_features, rank, device=dev, dtype=dt))
        nn.init.kaiming_uniform_(self.lora_a, a=math.sqrt(5))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.linear(x, self.weight, self.bias) + F.linear(F.linear(x, self.lora_a), self.lora_b) * self.scale

    def merged_weight(self) -> torch.Tensor:
        return self.weight + (self.lora_b.float() @ self.lora_a.float()).to(self.weight.dtype) * self.scale

    def extra_repr(self) -> str:
        return f"in={self.in_features}, out={self.out_features}, rank={self.rank}, alpha={self.alpha}"


def apply_lora(module: nn.Module, rank: int, alpha: float) -> list[str]:
    """Freeze `module` and wrap each of its nn.Linear in a LoRALinear (in place). -> wrapped names."""
    for p in module.parameters():
        p.requires_grad_(False)
    names = []
    for name, child in list(module.named_modules()):
        for attr, sub in list(child.named_children()):
            if isinstance(sub, nn.Linear):
                setattr(child, attr, LoRALinear(sub, rank, alpha))
                names.append(f"{name}.{attr}" if name else attr)
    return names


def merged_state_dict(model: nn.Module, values: dict[str, torch.Tensor] | None = None) -> dict[str, torch.Tensor]:
    """model.state_dict() with every LoRALinear merged into its plain `weight` and the lora_* keys dropped.
    `values` (e.g. EMA weights) replace the model's tensors of the same names before merging."""
    state = dict(model.state_dict())
    if values:
        state.update(values)
    for name, mod in model.named_modules():
        if isinstance(mod, LoRALinear):
            pre = f"{name}." if name else ""
            a, b = state.pop(pre + "lora_a"), state.pop(pre + "lora_b")
            w = state[pre + "weight"]
            state[pre + "weight"] = w + (b.float() @ a.float()).to(w.dtype) * mod.scale
    return state
