"""Action heads: how the action expert's tokens are built and read out, trained and sampled.

`ActionHead` holds what every head shares: the state token S = Linear(P -> C2) of the normalized, padded state,
and the H action tokens, pi0-style token MLP Linear(P -> C2)(x) ++ time_embedding(s) -> Linear(2*C2 -> C2) ->
swish -> Linear(C2 -> C2), read out by `action_out`. Each head (registered by name in model/registry.py) says what
the tokens carry and how a chunk is trained and sampled:
- `flow` (ContextFlow): noisy chunks x_s; out Linear(C2 -> P) predicts the velocity; K Euler steps (flow.py).
- `l1`: the tokens built from a zero chunk at s = 0, one forward, an MLP readout regresses the chunk; L1 loss.
- `diffusion`: the noisy chunk with the noise level as time; epsilon prediction; DDIM in K steps (diffusion.py).

Numerics "pi0" (config.py) embed the noise level t = 1 - s, pi0's time variable, in float64 as openpi does, so pi0's
action_time_mlp_* weights see the inputs they were trained on; "legacy" embeds s in float32. pi0 predicts the
velocity noise - actions, the negative of ours: its action_out_proj is imported negated (model/pi0.py).

Padded action dims (action_dim..P) are exactly zero everywhere: no noise is drawn on them (`real_dims` masks the
noise in training and in `ContextFlowPolicy.make_noise`) and the readout is zero there, so sampling keeps them at
zero as training saw them (an untrained velocity on them would otherwise drift the action expert's inputs).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from .config import ModelConfig
from .diffusion import ddim_sample, diffusion_inputs
from .flow import Predict, euler_sample, flow_targets, sample_time, time_embedding


def pi0_time_embedding(t: torch.Tensor, dim: int, min_period: float = 4e-3, max_period: float = 4.0) -> torch.Tensor:
    """pi0's sin-cos embedding of the noise level t [B] -> float32 [B, dim]: periods geometric from min to max,
    computed in float64 (float32 on MPS, which has no float64), as openpi's create_sinusoidal_pos_embedding."""
    dtype = torch.float32 if t.device.type == "mps" else torch.float64
    fraction = torch.linspace(0.0, 1.0, dim // 2, dtype=dtype, device=t.device)
    period = min_period * (max_period / min_period) ** fraction
    angle = (1.0 / period * 2 * math.pi)[None, :] * t.to(dtype)[:, None]
    return torch.cat([torch.sin(angle), torch.cos(angle)], dim=1).float()


class ActionHead(nn.Module):
    """The shared tokens and readout; a head overrides `error` and `sample` (and `make_readout` for another
    readout). Class attributes: `supports_rtc` (real-time chunking guides its sampler, model/rtc.py) and
    `pi0_readout` (its readout predicts what pi0's action_out_proj did, so model/pi0.py imports it)."""

    supports_rtc = False
    pi0_readout = False

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        w, p = cfg.action.width, cfg.pad_dim
        self.state_proj = nn.Linear(p, w)
        self.action_in = nn.Linear(p, w)
        self.time_mlp_in = nn.Linear(2 * w, w)
        self.time_mlp_out = nn.Linear(w, w)
        self.action_out = self.make_readout(w, p)

    def make_readout(self, width: int, pad_dim: int) -> nn.Module:
        """A outputs [.., C2] -> [.., P]."""
        return nn.Linear(width, pad_dim)

    def real_dims(self, device: torch.device | str) -> torch.Tensor:
        """[P]: 1 on the robot's action dims, 0 on padding."""
        return (torch.arange(self.cfg.pad_dim, device=device) < self.cfg.action_dim).float()

    def embed_state(self, state: torch.Tensor) -> torch.Tensor:
        """state [B, P] -> S token [B, 1, C2]."""
        return self.state_proj(state.to(self.state_proj.weight.dtype))[:, None]

    def embed_actions(self, x: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        """x [B, H, P], s [B] -> A tokens [B, H, C2]."""
        dtype = self.action_in.weight.dtype
        a = self.action_in(x.to(dtype))
        if self.cfg.numerics == "pi0":
            t = pi0_time_embedding(1.0 - s.float(), a.shape[-1])
        else:
            t = time_embedding(s, a.shape[-1])
        t = t.to(dtype)[:, None].expand_as(a)
        return self.time_mlp_out(F.silu(self.time_mlp_in(torch.cat([a, t], dim=-1))))

    def readout(self, h: torch.Tensor) -> torch.Tensor:
        """A outputs [B, H, C2] -> [B, H, P] (velocity, chunk or epsilon, by head)."""
        return self.action_out(h).float() * self.real_dims(h.device)

    def loss(self, predict: Predict, actions: torch.Tensor, weight: torch.Tensor) -> dict[str, torch.Tensor]:
        """actions [B, H, P] normalized targets; weight [B, H, P] (valid steps x real dims) ->
        {"loss": the weighted mean, "loss_dims": [P] the same mean per action dim (detached, for the curve)}."""
        # drawn for every head, l1 too, so the global RNG stream (hence a training run) does not depend on the head
        noise = torch.randn_like(actions) * self.real_dims(actions.device)
        werr = self.error(predict, actions, noise) * weight
        per_dim = werr.detach().sum((0, 1)) / weight.sum((0, 1)).clamp(min=1.0)
        return {"loss": werr.sum() / weight.sum().clamp(min=1.0), "loss_dims": per_dim}

    def error(self, predict: Predict, actions: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """Per-element training error [B, H, P] of one batch (noise: standard normal on the real dims)."""
        raise NotImplementedError

    def sample(self, predict: Predict, noise: torch.Tensor, steps: int | None = None) -> torch.Tensor:
        """noise [B, H, P] -> normalized, padded actions [B, H, P], in `steps` (unset: the config's flow_steps)."""
        raise NotImplementedError

    @property
    def forwards_per_sample(self) -> int:
        return self.cfg.flow_steps


class FlowHead(ActionHead):
    """Flow matching (flow.py): squared error of the velocity at a Beta-drawn time; K Euler steps."""

    supports_rtc = True
    pi0_readout = True  # the velocity, negated on import (model/pi0.py)

    def error(self, predict: Predict, actions: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        s = sample_time(actions.shape[0], self.cfg.flow_beta, actions.device)
        x, target = flow_targets(actions, noise, s)
        return (predict(x, s) - target) ** 2

    def sample(self, predict: Predict, noise: torch.Tensor, steps: int | None = None) -> torch.Tensor:
        return euler_sample(predict, noise, steps or self.cfg.flow_steps)


class L1Head(ActionHead):
    """MLP regression of the whole chunk in one forward (inputs: a zero chunk at s = 0); L1 loss."""

    def make_readout(self, width: int, pad_dim: int) -> nn.Module:
        return nn.Sequential(nn.Linear(width, width), nn.GELU(approximate="tanh"), nn.Linear(width, pad_dim))

    def _regress(self, predict: Predict, like: torch.Tensor) -> torch.Tensor:
        return predict(torch.zeros_like(like), torch.zeros(like.shape[0], device=like.device))

    def error(self, predict: Predict, actions: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        return (self._regress(predict, actions) - actions).abs()

    def sample(self, predict: Predict, noise: torch.Tensor, steps: int | None = None) -> torch.Tensor:
        return self._regress(predict, noise)

    @property
    def forwards_per_sample(self) -> int:
        return 1


class DiffusionHead(ActionHead):
    """DDPM epsilon prediction at a uniformly drawn level; deterministic DDIM in K steps (diffusion.py)."""

    def error(self, predict: Predict, actions: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        x, tau = diffusion_inputs(actions, noise, self.cfg.diffusion_train_steps)
        return (predict(x, tau) - noise) ** 2

    def sample(self, predict: Predict, noise: torch.Tensor, steps: int | None = None) -> torch.Tensor:
        return ddim_sample(predict, noise, steps or self.cfg.flow_steps, self.cfg.diffusion_train_steps)
