"""Training-only heads on what the simulator knows and the cameras do not (DESIGN.md "Training-only supervision").

A pretrained vision encoder brings the knowledge of where objects are; a from-scratch one on a few scenes does not
(docs/history/2026-12-16-clean-labels.md: on objects it never grasped, the policy closes 4-7 cm off). The collector's labels
(`contextflow-collect --labels`) supervise that directly, through features the model exposes
(`ContextFlowPolicy.compute_loss(batch, features=True)`):

- `pos`: from block S's output (which has read the demo and the observation), where the object the demo grasps is
  now and where it goes, relative to the hand: (target_pos, destination_pos) in units of `POS_UNIT_M`, smooth L1.
- `role`: from the current image patches after the context expert (they have attended to the demo), each patch's
  mix of roles (SEG_ROLES: background, robot, the demo's target, its destination, other objects): soft cross-entropy
  against the role histogram of the patch's pixels. Telling the target apart needs the demo.
- `objectness`: from the vision tokens themselves (before any demo), background / robot / any object, the same way.

Samples from datasets without labels (the earlier collections) count for the action loss only. The heads are saved
with the training state (train_state/aux.safetensors), never in a served checkpoint.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..datasets import SEG_ROLES

POS_UNIT_M = 0.1  # positions in 10 cm units (the scene spans about +-0.5 m around the hand)
POS_KEYS = ("target_pos", "destination_pos")
POS_DIM = 3 * len(POS_KEYS)  # (target xyz, destination xyz) relative to the hand
# objectness classes: background, robot, any object
_OBJECTNESS = torch.tensor([0 if r == "background" else 1 if r == "robot" else 2 for r in SEG_ROLES])
NAMES = ("pos", "role", "objectness")


@dataclass
class AuxLabels:
    pos: torch.Tensor  # f32 [B, 6] in POS_UNIT_M
    pos_valid: torch.Tensor  # bool [B]
    seg: torch.Tensor  # uint8 [B, C, H, W] role ids (zeros where invalid)
    seg_valid: torch.Tensor  # bool [B, C]

    def to(self, device: torch.device | str) -> "AuxLabels":
        return AuxLabels(*(t.to(device) for t in (self.pos, self.pos_valid, self.seg, self.seg_valid)))


@dataclass
class LabeledBatch:
    """The model's TrainBatch and the labels of its samples (what MicroBatches yields when aux heads train)."""

    train: object  # model.batch.TrainBatch
    labels: AuxLabels

    def to(self, device: torch.device | str) -> "LabeledBatch":
        return LabeledBatch(self.train.to(device), self.labels.to(device))


def collate_labels(labels: list[dict | None], cameras: tuple[str, ...], image_size: tuple[int, int]) -> AuxLabels:
    """Per sample the labels at its frame ({} or None: none) -> AuxLabels."""
    b, (h, w) = len(labels), image_size
    pos = np.zeros((b, POS_DIM), np.float32)
    pos_valid = np.zeros(b, bool)
    seg = np.zeros((b, len(cameras), h, w), np.uint8)
    seg_valid = np.zeros((b, len(cameras)), bool)
    for i, lab in enumerate(labels):
        lab = lab or {}
        if all(k in lab for k in POS_KEYS):
            pos[i] = np.concatenate([lab[k] for k in POS_KEYS]) / POS_UNIT_M
            pos_valid[i] = True
        for c, cam in enumerate(cameras):
            mask = lab.get(f"seg.{cam}")
            if mask is not None:
                if mask.shape != (h, w):
                    raise ValueError(f"label seg.{cam}: expected [{h}, {w}] (the model's image size), "
                                     f"got {list(mask.shape)}")
                if mask.max(initial=0) >= len(SEG_ROLES):
                    raise ValueError(f"label seg.{cam}: role ids must be < {len(SEG_ROLES)} ({SEG_ROLES})")
                seg[i, c], seg_valid[i, c] = mask, True
    return AuxLabels(torch.from_numpy(pos), torch.from_numpy(pos_valid), torch.from_numpy(seg),
                     torch.from_numpy(seg_valid))


def patch_histograms(seg: torch.Tensor, grid: tuple[int, int], classes: int) -> torch.Tensor:
    """Role ids [B, C, H, W] -> each patch's share of each class [B, C, gh * gw, classes] (rows sum to 1)."""
    b, c, h, w = seg.shape
    onehot = F.one_hot(seg.long(), classes).float().view(b * c, h, w, classes).permute(0, 3, 1, 2)
    pooled = F.adaptive_avg_pool2d(onehot, grid)  # [B*C, K, gh, gw]
    return pooled.flatten(2).transpose(1, 2).reshape(b, c, grid[0] * grid[1], classes)


def _position_loss(estimate: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Smooth L1 (beta 1 cm) of the estimate against the labels, over the samples that have them (0 if none)."""
    err = F.smooth_l1_loss(estimate, target, beta=0.1, reduction="none").mean(-1)
    v = valid.float()
    return (err * v).sum() / v.sum().clamp(min=1)


def _soft_cross_entropy(logits: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """logits/target [B, C, P, K], valid [B, C] -> mean over the valid cameras' patches."""
    per_patch = -(target * F.log_softmax(logits.float(), -1)).sum(-1).mean(-1)  # [B, C]
    return (per_patch * valid).sum() / valid.sum().clamp(min=1)


class AuxHeads(nn.Module):
    def __init__(self, context_width: int, action_width: int, grid: tuple[int, int]) -> None:
        super().__init__()
        self.grid = grid
        self.pos = nn.Sequential(nn.Linear(action_width, action_width), nn.GELU(), nn.Linear(action_width, POS_DIM))
        self.role = nn.Linear(context_width, len(SEG_ROLES))
        self.objectness = nn.Linear(context_width, 3)

    def forward(self, features: dict, labels: AuxLabels) -> dict[str, torch.Tensor]:
        """-> {"pos", "role", "objectness"}: each loss a scalar (0 when no sample of the batch has its labels)."""
        roles = patch_histograms(labels.seg, self.grid, len(SEG_ROLES))  # [B, C, P, K]
        objectness = torch.zeros(*roles.shape[:-1], 3, device=roles.device).index_add_(
            -1, _OBJECTNESS.to(roles.device), roles)
        return {"pos": _position_loss(self.pos(features["state"].float()), labels.pos, labels.pos_valid),
                "role": _soft_cross_entropy(self.role(features["obs_patches"]), roles, labels.seg_valid),
                "objectness": _soft_cross_entropy(self.objectness(features["patches"]), objectness,
                                                  labels.seg_valid)}
