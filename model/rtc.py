"""Real-time chunking (Black et al. 2025): guide the flow sampler so a new chunk continues the old one.

While chunk k executes, chunk k+1 is computed. Its first d rows (d = inference delay in control steps) will have run
from chunk k anyway, so sampling is steered toward chunk k's unexecuted remainder Y there, with weights that decay
to 0 across the rest of the overlap. In our convention (flow.py: s = 0 noise -> 1 data, x_s = (1-s)eps + s a,
velocity v = a - eps), which is the kinetix reference's (time 0 = noise -> 1 = data), one guided Euler step is

    x1_hat     = x_s + (1 - s) v(x_s, s)                      one-step estimate of the clean chunk
    error      = (Y - x1_hat) * W                             W: prefix weights [H] x real action dims
    correction = VJP of x1_hat w.r.t. x_s applied to error    (Jacobian-free variant: correction = error)
    w          = min(c * inv_r2, beta),  inv_r2 = (s^2 + (1-s)^2) / (1-s)^2,  c = (1-s)/s  (s = 0: w = beta)
    v         <- v + w * correction
    x_{s+1/K}  = x_s + v / K

Prefix weights over the H rows (kinetix `get_prefix_weights`, schedule "exp") with start = d, end = H - s:
1 for i < d, an exponential ramp down to 0 over d <= i < end, 0 for i >= end and where the previous chunk has
no row (i >= n). Weights that are all zero give plain sampling bit for bit (w * 0 == 0): requests with and without
RTC share one batch. Only the flow head samples this way. The client side (queue, delay, splice) is
contextflow.client.ChunkExecutor.

With an action prior (prior.py) the executed chunk is prior + c * correction (c: correction_scale), and only the
correction is sampled. The prior re-aligns to the demo and tracks back onto its path at every chunk, so it alone
jumps at a switch, and guiding the flow cannot move it (at c = 0 the flow is not even run). So the prior first
follows the frozen prefix, `Guidance.inpaint`: prior' = prior + W * (Y - prior), guidance's limit for what is not
sampled; then the head is guided toward what prior' leaves, (Y - prior') / c (`Guidance.relative_to`): the executed
chunk is steered toward Y at every scale. Rows with weights 0 keep the prior as it is, bit for bit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import torch

from .flow import Predict


@dataclass(frozen=True)
class RTCConfig:
    """Defaults a request may override (its `beta`, `jacobian`)."""

    beta: float = 5.0  # cap on the guidance weight (the paper's max guidance weight)
    jacobian: bool = True  # False: correction = error (LeRobot's variant; no backward pass: cheaper, docs/RTC.md)


def prefix_weights(delay: int, horizon: int, rows: int, chunk: int) -> np.ndarray:
    """float32 [chunk]: 1 for i < delay, exp-decaying to 0 at i = chunk - horizon, 0 from there and for i >= rows."""
    end = chunk - horizon
    start = min(delay, end)
    i = np.arange(chunk, dtype=np.float64)
    w = np.clip((start - 1 - i) / (end - start + 1) + 1, 0.0, 1.0)
    w = w * np.expm1(w) / (math.e - 1)
    w[(i >= end) | (i >= rows)] = 0.0
    return w.astype(np.float32)


def guidance_weight(s: torch.Tensor, beta: torch.Tensor) -> torch.Tensor:
    """[B]: min(c * inv_r2, beta) at flow time s [B] (s < 1; s = 0 gives beta)."""
    s = s.double()
    inv_r2 = (s ** 2 + (1 - s) ** 2) / (1 - s) ** 2
    c = torch.where(s > 0, (1 - s) / s.clamp(min=1e-12), torch.full_like(s, math.inf))
    return torch.minimum(c * inv_r2, beta.double()).float()


@dataclass
class Guidance:
    """What the guided sampler needs per batch row (rows without RTC have weights 0)."""

    target: torch.Tensor  # f32 [B, H, P]: the previous chunk's remainder Y, normalized, zero-padded
    weights: torch.Tensor  # f32 [B, H, P]: prefix weights x real action dims
    beta: torch.Tensor  # f32 [B]
    jacobian: torch.Tensor  # bool [B]: correction through the VJP (else correction = error)

    @staticmethod
    def build(requests: list[dict | None], target: torch.Tensor, rows: torch.Tensor, real_dims: torch.Tensor,
              config: RTCConfig = RTCConfig()) -> "Guidance":
        """requests[i]: None or {"delay": d, "horizon": s, "beta"?: float, "jacobian"?: bool}; target [B, H, P]
        and rows [B] (rows of Y per sample) from Collator.prev_chunks."""
        b, h, _ = target.shape
        w = np.zeros((b, h), np.float32)
        beta = np.full(b, config.beta, np.float32)
        jac = np.zeros(b, bool)
        for k, r in enumerate(requests):
            if r is None:
                continue
            d, s = int(r["delay"]), int(r["horizon"])
            if not 0 <= d <= s <= h:
                raise ValueError(f"rtc: expected 0 <= delay <= horizon <= {h}, got delay {d}, horizon {s}")
            w[k] = prefix_weights(d, s, int(rows[k]), h)
            beta[k] = config.beta if r.get("beta") is None else float(r["beta"])
            jac[k] = (config.jacobian if r.get("jacobian") is None else bool(r["jacobian"])) and bool(w[k].any())
            if not beta[k] > 0:
                raise ValueError(f"rtc.beta: expected > 0, got {beta[k]}")
        dev = target.device
        weights = torch.from_numpy(w).to(dev)[:, :, None] * real_dims[None, None]
        return Guidance(target, weights, torch.from_numpy(beta).to(dev), torch.from_numpy(jac).to(dev))

    def inpaint(self, prior: torch.Tensor) -> torch.Tensor:
        """A deterministic part of the chunk (the action prior [B, H, P]) given the frozen prefix: moved toward the
        target by the prefix weights, so the previous chunk's rest on the frozen rows, the ramp between, the prior
        itself where the weights are 0 (rows without RTC: exactly). Guidance of the flow cannot move what the flow
        does not sample; this is its limit (beta -> inf) for such a part."""
        moved = prior.float() + self.weights * (self.target - prior.float())
        return torch.where(self.weights > 0, moved.to(prior.dtype), prior)

    def relative_to(self, base: torch.Tensor, scale: float) -> "Guidance":
        """The guidance of a head that samples (chunk - base) / scale: the target in its units (scale > 0)."""
        return replace(self, target=(self.target - base.float()) / scale)


def guided_velocity(predict: Predict, x: torch.Tensor, s: torch.Tensor, g: Guidance,
                    real_dims: torch.Tensor) -> torch.Tensor:
    """v + w * correction at (x [B, H, P], s [B]); `predict` must build a fresh graph per call (no KV written in
    place into a buffer another step reuses)."""
    use_vjp = bool(g.jacobian.any())
    with torch.enable_grad() if use_vjp else torch.no_grad():  # no graph at all for the Jacobian-free variant
        x_in = x.detach().requires_grad_(use_vjp)
        v = predict(x_in, s).float()
        x1 = x_in + (1 - s)[:, None, None] * v  # one-step estimate of the clean chunk
        error = (g.target - x1.detach()) * g.weights
        correction = error
        if use_vjp:
            cot = error * g.jacobian[:, None, None]  # rows without the Jacobian: contribute nothing
            (vjp,) = torch.autograd.grad(x1, x_in, grad_outputs=cot)
            correction = torch.where(g.jacobian[:, None, None], vjp, error)
    # padded action dims stay exactly zero (heads.py): the VJP reaches them through the input projection
    correction = correction * real_dims
    return v.detach() + guidance_weight(s, g.beta)[:, None, None] * correction


def guided_euler_sample(predict: Predict, noise: torch.Tensor, steps: int, g: Guidance,
                        real_dims: torch.Tensor) -> torch.Tensor:
    """flow.euler_sample with RTC guidance: the same K steps of size 1/K from s = 0 (noise) to 1."""
    x = noise.float()
    dt = 1.0 / steps
    for k in range(steps):
        s = torch.full((x.shape[0],), k * dt, device=x.device)
        x = x + dt * guided_velocity(predict, x, s, g, real_dims)
    return x
