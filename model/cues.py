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

Demo anchors (`ModelConfig.cue_source="demo"`): the cues come from the demo itself instead of block S's estimate:
where the demo's hand was when it first commanded the gripper closed (its grasp) and when it next commanded it
open (its release), relative to the hand now. No label and no vision is involved, so it is the same at training and
serving. Why it helps: LIBERO's initial states move the objects by little, and the demo's grasp point lies 1.0-2.4 cm
(median per task) from the test episode's expert grasp on all eight evaluated tasks, held-out ones included, while
the policy's own chunks close 2.1-9.4 cm off it on the held-out tasks (docs/RESULTS.md, session 11). The layout is
LIBERO's: the hand's xyz is state[ANCHOR_XYZ], the gripper is the last action dim, closing when > 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

CUE_UNIT_M = 0.1  # cues are in 10 cm units (the scene spans about +-0.5 m around the hand)
CUE_DIM = 6  # (target xyz, destination xyz) relative to the hand


ANCHOR_XYZ = (0, 1, 2)  # the hand's position in the state vector (LIBERO: eef_x, eef_y, eef_z)


def demo_anchor(state: torch.Tensor, state_mask: torch.Tensor, actions: torch.Tensor, action_mask: torch.Tensor,
                stats, action_dim: int) -> torch.Tensor:
    """A demo batch's grasp and release points in robot units, f32 [B, 6]: the hand (state[ANCHOR_XYZ]) at the
    first action that closes the gripper and at the next one that opens it (the demo's last state where there is
    none). States and actions are the subsampled, normalized rows of DemoBatch (their indices map proportionally;
    they coincide when there are as many of each)."""
    hand = stats.unnormalize_dims(state, "state", list(ANCHOR_XYZ))  # [B, N2, 3]
    grip = stats.unnormalize_dims(actions, "actions", action_dim - 1)  # [B, N3]
    steps = torch.arange(grip.shape[1], device=grip.device)
    last = action_mask.long().sum(1).clamp(min=1) - 1  # [B]
    closes = (grip > 0) & action_mask
    grasp = torch.where(closes.any(1), closes.float().argmax(1), last)
    opens = (grip <= 0) & action_mask & (steps[None] > grasp[:, None])
    release = torch.where(opens.any(1), opens.float().argmax(1), last)
    n_states = state_mask.long().sum(1).clamp(min=1)

    def hand_at(k: torch.Tensor) -> torch.Tensor:  # action index -> the state row of the same moment
        j = torch.round(k.float() * (n_states - 1) / last.clamp(min=1).float()).long().clamp(max=hand.shape[1] - 1)
        return hand[torch.arange(len(k), device=k.device), j]
    return torch.cat([hand_at(grasp), hand_at(release)], 1)


def anchor_cues(anchor: torch.Tensor, state: torch.Tensor, stats) -> torch.Tensor:
    """Demo anchors [B, 6] and the normalized current state [B, pad_dim] -> cues [B, CUE_DIM]: the grasp and release
    points relative to the hand now, in CUE_UNIT_M (the labels' frame and units)."""
    hand = stats.unnormalize_dims(state, "state", list(ANCHOR_XYZ))
    return (anchor - hand.repeat(1, 2)) / CUE_UNIT_M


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
