"""Flow matching (paper Sec. 3) and the sinusoidal time embedding.

Convention (the paper's): s = 0 is noise, s = 1 is data.
    x_s = (1 - s) * eps + s * a,    target velocity u = a - eps,    eps ~ N(0, I)
Sampling integrates ds/dt = u_theta from s = 0 to 1 in K forward Euler steps of size 1/K:
    x_{s + 1/K} = x_s + (1/K) * u_theta(x_s, s)
Training time: the official code (openpi, in the mirrored convention t = 1 - s) draws the noise level
t ~ Beta(1.5, 1) * 0.999 + 0.001, which weights noisy inputs more; the paper's text writes Beta(1.5, 1) for its own
s. "Same model" means the same distribution of noise levels, so we draw t from config.flow_beta and set s = 1 - t.
This is exactly openpi's schedule written in the paper's variable.
"""

from __future__ import annotations

import math
from typing import Callable

import torch

Predict = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]  # (x [B, H, P], s [B]) -> [B, H, P]


def time_embedding(s: torch.Tensor, dim: int, min_period: float = 4e-3, max_period: float = 4.0) -> torch.Tensor:
    """Sin-cos embedding of scalar times s [B] -> [B, dim], periods geometric from min to max (pi0)."""
    fraction = torch.linspace(0.0, 1.0, dim // 2, device=s.device, dtype=torch.float32)
    period = min_period * (max_period / min_period) ** fraction
    angle = s.float()[:, None] * (2 * math.pi / period)[None]
    return torch.cat([torch.sin(angle), torch.cos(angle)], dim=-1)


def sample_time(batch: int, beta: tuple[float, float], device: torch.device | str) -> torch.Tensor:
    """s [B] for training: noise level t ~ Beta(beta) * 0.999 + 0.001, s = 1 - t (global torch RNG)."""
    dist = torch.distributions.Beta(torch.tensor(float(beta[0])), torch.tensor(float(beta[1])))
    return (1.0 - (dist.sample((batch,)) * 0.999 + 0.001)).to(device)


def flow_targets(actions: torch.Tensor, noise: torch.Tensor, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """-> (x_s, u): noisy chunk and target velocity. actions/noise [B, H, P], s [B]."""
    s_ = s[:, None, None].to(actions.dtype)
    return (1 - s_) * noise + s_ * actions, actions - noise


def euler_sample(predict: Predict, noise: torch.Tensor, steps: int) -> torch.Tensor:
    """Integrate from s = 0 (noise) to s = 1 in `steps` Euler steps. noise [B, H, P] float32 -> actions."""
    x = noise.float()
    dt = 1.0 / steps
    for k in range(steps):
        s = torch.full((x.shape[0],), k * dt, device=x.device)
        x = x + dt * predict(x, s).float()
    return x
