"""The training objective: the policy's action loss (flow matching, or its head's) plus the training-only heads'
weighted losses on simulator labels (train/aux.py)."""

from __future__ import annotations

import torch
from torch import nn

from ..model import ContextFlowPolicy
from ..model.batch import TrainBatch
from .aux import AuxHeads, LabeledBatch


class LossModule(nn.Module):
    """forward(batch) -> scalar loss, so DDP sees a forward call; `last_dims` keeps the per-dim loss and
    `last_aux` the training-only heads' losses (unweighted) when `aux` trains beside the policy: the objective is
    then the action loss plus their weighted sum, and the loss curve's "loss" stays the action loss alone."""

    def __init__(self, policy: ContextFlowPolicy, aux: AuxHeads | None = None,
                 aux_weights: dict[str, float] | None = None) -> None:
        super().__init__()
        self.policy, self.aux = policy, aux
        self.aux_weights = dict(aux_weights or {})
        self.last_dims: torch.Tensor | None = None
        self.last_aux: dict[str, torch.Tensor] = {}

    def forward(self, batch: TrainBatch | LabeledBatch) -> torch.Tensor:
        if not isinstance(batch, LabeledBatch):
            out = self.policy.compute_loss(batch)
            self.last_dims = out["loss_dims"]
            return out["loss"]
        out = self.policy.compute_loss(batch.train, features=self.aux is not None)
        self.last_dims = out["loss_dims"]
        aux = self.aux(out["features"], batch.labels) if self.aux is not None else {}
        self.last_aux = {"action": out["loss"].detach(), **{k: v.detach() for k, v in aux.items()}}
        return out["loss"] + sum(self.aux_weights[k] * v for k, v in aux.items() if self.aux_weights[k])
