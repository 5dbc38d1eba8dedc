"""The training objective: the policy's action loss (flow matching, or its head's) plus the training-only heads'
weighted losses on simulator labels (train/aux.py) and the object cues' estimate loss (model/cues.py)."""

from __future__ import annotations

import torch
from torch import nn

from ..model import ContextFlowPolicy
from ..model.batch import TrainBatch
from ..model.cues import CueLabels
from .aux import AuxHeads, LabeledBatch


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

    def forward(self, batch: TrainBatch | LabeledBatch) -> torch.Tensor:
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
