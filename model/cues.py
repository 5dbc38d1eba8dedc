"""Object cues (`ModelConfig.object_cues`): the action tokens are told where the demo's object is.

The diagnosis behind it (docs/RESULTS.md, session 7): block S's output, having read the demo and the current
images, locates a held-out object to 1-3.4 cm, yet the chunks the action expert decodes from the same features
close 2-8 cm off it. So the estimate is made explicit and handed to the action side: from block S's output an MLP
estimates, relative to the hand, where the object the demo grasps is now and where it goes (6 numbers in units of
CUE_UNIT_M, the simulator labels' target_pos and destination_pos), and a linear map of that estimate is added to
every action token. Perception (where is it) and control (go there) are then separate problems, and the control
part can be learned on exact cues: in training a share of the samples get the label instead of the estimate
(`cue_teacher` in the training recipe), while serving always uses the estimate (no labels exist there).

The embedding starts at zero, so a checkpoint extended with cues answers exactly as before until it trains.

`cue_readout` adds a second, more direct path (`CueReadout`): the head's output gets sum_j G(h)_pj * cue_j, a gain
per output dim and cue dim that the action token's output h sets. An approach "move toward the object" is then a
gain the tokens choose per phase, not a position the transformer must carry from its input to its output: sessions
8-9 measured that the input bias alone leaves the actions where the images put them (true cues moved the grasp
proxy by 0.2 cm). It too starts at zero.

Blind action tokens (`CueLabels.blind` in training, `ModelConfig.blind_actions` when sampling): the action
tokens see the demo, the robot's state and the cues, not the current scene: block O (the current images and the
prompt, which attended to them) is hidden from them, and block S's entry in their KV is computed without O too
(the sighted S still makes the cue estimate). Trained on a share of the taught samples, it is what makes the cue
necessary: with the images in view the action expert learns to ignore it (session 10's run I: true cues moved the
proxy by < 0.1 cm), and with only the images hidden (session 10's J) the position still reached the action tokens
through S, which had read them.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

CUE_UNIT_M = 0.1  # cues are in 10 cm units (the scene spans about +-0.5 m around the hand)
CUE_DIM = 6  # (target xyz, destination xyz) relative to the hand


@dataclass
class CueLabels:
    """Training's cues for a batch: the labels and which samples feed them to the action tokens."""

    target: torch.Tensor  # f32 [B, CUE_DIM] in CUE_UNIT_M (the simulator's target_pos, destination_pos)
    valid: torch.Tensor  # bool [B]: the sample's dataset has labels
    teacher: torch.Tensor  # bool [B]: feed the label instead of the estimate (where valid)
    blind: torch.Tensor | None = None  # bool [B]: the action tokens do not see the current scene (see below)


class CueReadout(nn.Module):
    """What the cues add to the head's output: [B, H, P] = sum_j G(h)[.., p, j] * cue_j, G a linear map of A's
    outputs h (zero at the start)."""

    def __init__(self, width: int, pad_dim: int) -> None:
        super().__init__()
        self.pad_dim = pad_dim
        self.gain = nn.Linear(width, pad_dim * CUE_DIM)
        nn.init.zeros_(self.gain.weight)
        nn.init.zeros_(self.gain.bias)

    def forward(self, h: torch.Tensor, cues: torch.Tensor) -> torch.Tensor:
        """h [B, H, C2], cues [B, CUE_DIM] -> [B, H, P] float32."""
        g = self.gain(h).float().unflatten(-1, (self.pad_dim, CUE_DIM))
        return torch.einsum("bhpj,bj->bhp", g, cues.float())


class ObjectCues(nn.Module):
    def __init__(self, width: int, readout_dim: int | None = None) -> None:
        """`readout_dim` (the head's pad_dim): also the CueReadout path; None: the input bias only."""
        super().__init__()
        self.estimate = nn.Sequential(nn.Linear(width, width), nn.GELU(), nn.Linear(width, CUE_DIM))
        self.embed = nn.Linear(CUE_DIM, width)
        nn.init.zeros_(self.embed.weight)
        nn.init.zeros_(self.embed.bias)
        self.readout = CueReadout(width, readout_dim) if readout_dim is not None else None

    def forward(self, state_out: torch.Tensor) -> torch.Tensor:
        """Block S's output [B, C2] -> the estimated cues [B, CUE_DIM] (float32, CUE_UNIT_M units)."""
        return self.estimate(state_out).float()

    def action_bias(self, cues: torch.Tensor) -> torch.Tensor:
        """Cues [B, CUE_DIM] -> what is added to each action token [B, 1, C2]."""
        return self.embed(cues.to(self.embed.weight.dtype))[:, None]

    @staticmethod
    def loss(estimate: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """Smooth L1 (beta 1 cm) of the estimate against the labels, over the samples that have them (0 if none)."""
        err = F.smooth_l1_loss(estimate, target, beta=0.1, reduction="none").mean(-1)
        v = valid.float()
        return (err * v).sum() / v.sum().clamp(min=1)
