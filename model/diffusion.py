"""The `diffusion` head's schedule: DDPM training (epsilon prediction), deterministic DDIM sampling in few steps.

Noise level tau in (0, 1] (tau = 1 is pure noise) with the cosine schedule alpha_bar(tau); `train_steps` discrete
levels tau_i = (i + 1) / T for training; sampling visits `steps` of them from noisiest to cleanest (DDIM, eta=0).
The network sees tau through the same sinusoidal time embedding as the flow head.
"""

from __future__ import annotations

import math

import torch

from .flow import Predict

CLIP = 5.0  # predicted clean chunks are clipped to +-5 (normalized units) so early DDIM steps cannot blow up


def alpha_bar(tau: torch.Tensor) -> torch.Tensor:
    f = lambda t: torch.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2  # noqa: E731
    return (f(tau.float()) / f(torch.zeros_like(tau.float()))).clamp(1e-3, 1.0)


def diffusion_inputs(actions: torch.Tensor, noise: torch.Tensor,
                     train_steps: int) -> tuple[torch.Tensor, torch.Tensor]:
    """-> (x_tau, tau [B]) for a uniformly drawn level (global torch RNG). actions/noise [B, H, P]."""
    i = torch.randint(0, train_steps, (actions.shape[0],), device=actions.device)
    tau = (i + 1).float() / train_steps
    ab = alpha_bar(tau)[:, None, None]
    return ab.sqrt() * actions + (1 - ab).sqrt() * noise, tau


def ddim_sample(predict: Predict, noise: torch.Tensor, steps: int, train_steps: int) -> torch.Tensor:
    x = noise.float()
    levels = torch.linspace(train_steps, 1, steps, device=x.device).round() / train_steps  # tau, noisy -> clean
    for k in range(steps):
        tau = levels[k].expand(x.shape[0])
        ab = alpha_bar(tau)[:, None, None]
        eps = predict(x, tau).float()
        a0 = ((x - (1 - ab).sqrt() * eps) / ab.sqrt()).clamp(-CLIP, CLIP)
        if k == steps - 1:
            return a0
        ab_next = alpha_bar(levels[k + 1].expand(x.shape[0]))[:, None, None]
        x = ab_next.sqrt() * a0 + (1 - ab_next).sqrt() * eps
    return x
