"""Exponential moving average of the trainable parameters (float32 shadow copies)."""

from __future__ import annotations

import torch
from torch import nn


class EMA:
    def __init__(self, model: nn.Module, decay: float) -> None:
        if not 0.0 < decay < 1.0:
            raise ValueError(f"EMA decay must be in (0, 1), got {decay}")
        self.decay = decay
        self.shadow = {n: p.detach().float().clone() for n, p in model.named_parameters() if p.requires_grad}

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        for n, p in model.named_parameters():
            if n in self.shadow:
                self.shadow[n].lerp_(p.detach().float(), 1.0 - self.decay)

    def values(self, model: nn.Module) -> dict[str, torch.Tensor]:
        """The shadow weights in the model's dtypes (what a checkpoint stores instead of the live weights)."""
        params = dict(model.named_parameters())
        return {n: v.to(params[n].dtype) for n, v in self.shadow.items()}

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {n: v.contiguous() for n, v in self.shadow.items()}

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        missing = sorted(set(self.shadow) - set(state))
        if missing:
            raise ValueError(f"EMA state lacks {missing[:5]}")
        for n in self.shadow:
            self.shadow[n] = state[n].float().to(self.shadow[n].device).clone()
