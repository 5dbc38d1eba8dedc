"""Small building blocks shared by the vision encoder, the compressors and the experts."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


class RMSNorm(nn.Module):
    """Gemma-style RMSNorm, computed in float32 for stability under bf16.

    offset=True is Gemma's (and pi0's) parameterization: x * rsqrt(mean(x^2) + eps) * (1 + w), w initialized to 0,
    so a pi0 norm weight is copied as is; offset=False scales by w itself (initialized to 1; "legacy" numerics)."""

    def __init__(self, dim: int, eps: float = 1e-6, offset: bool = False) -> None:
        super().__init__()
        self.eps, self.offset = eps, offset
        self.weight = nn.Parameter(torch.zeros(dim) if offset else torch.ones(dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x32 = x.float()
        x32 = x32 * torch.rsqrt(x32.pow(2).mean(-1, keepdim=True) + self.eps)
        w = self.weight.float()
        return (x32 * (1.0 + w if self.offset else w)).to(x.dtype)


class ScaledEmbedding(nn.Embedding):
    """Token embedding times a constant (pi0: language tokens x sqrt(width), in the weight's dtype). The table is
    initialized with std 1/scale, so the scaled tokens start at unit scale like an unscaled N(0, 1) table."""

    def __init__(self, num: int, dim: int, scale: float = 1.0) -> None:
        super().__init__(num, dim)
        self.scale = scale
        if scale != 1.0:
            nn.init.normal_(self.weight, std=1.0 / scale)

    def forward(self, ids: torch.Tensor) -> torch.Tensor:
        out = super().forward(ids)
        return out if self.scale == 1.0 else out * torch.tensor(self.scale, dtype=out.dtype)


class GatedMLP(nn.Module):
    """Gemma's gated GELU MLP: down(gelu(gate(x)) * up(x))."""

    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.gate = nn.Linear(dim, hidden, bias=False)
        self.up = nn.Linear(dim, hidden, bias=False)
        self.down = nn.Linear(hidden, dim, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.down(F.gelu(self.gate(x), approximate="tanh") * self.up(x))


class MLP(nn.Module):
    """Plain two-layer GELU MLP (ViT and compressor blocks)."""

    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.fc1(x), approximate="tanh"))


def guard_rows(mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Make fully masked attention rows attend everywhere (no NaN); returns (safe mask, row has any key)."""
    any_key = mask.any(-1, keepdim=True)
    return mask | ~any_key, any_key


def attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, mask: torch.Tensor | None = None,
              enable_gqa: bool = False) -> torch.Tensor:
    """scaled_dot_product_attention; under CPU autocast it runs in float32: the CPU's bf16 attention backward is
    slower than fp32's, while the matmuls around it gain from bf16 (measured: docs/RESULTS.md, "Training
    throughput")."""
    if q.device.type == "cpu" and torch.is_autocast_enabled("cpu"):
        with torch.autocast("cpu", enabled=False):
            mask = mask if mask is None or mask.dtype == torch.bool else mask.float()
            return F.scaled_dot_product_attention(q.float(), k.float(), v.float(), attn_mask=mask,
                                                  enable_gqa=enable_gqa).to(q.dtype)
    return F.scaled_dot_product_attention(q, k, v, attn_mask=mask, enable_gqa=enable_gqa)


class Attention(nn.Module):
    """Multi-head attention with biases (ViT / compressor). `mask`: bool [B, Tq, Tk], True = may attend."""

    def __init__(self, dim: int, heads: int, kv_dim: int | None = None) -> None:
        super().__init__()
        self.heads = heads
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(kv_dim or dim, 2 * dim)
        self.out = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor, ctx: torch.Tensor | None = None,
                mask: torch.Tensor | None = None) -> torch.Tensor:
        ctx = x if ctx is None else ctx
        b, tq, d = x.shape
        tk = ctx.shape[1]
        q = self.q(x).view(b, tq, self.heads, -1).transpose(1, 2)  # [B, h, Tq, hd]
        k, v = self.kv(ctx).view(b, tk, 2, self.heads, -1).permute(2, 0, 3, 1, 4)  # [B, h, Tk, hd] each
        any_key = None
        if mask is not None:
            mask, any_key = guard_rows(mask)
            mask = mask[:, None]
        o = attention(q, k, v, mask)
        o = self.out(o.transpose(1, 2).reshape(b, tq, d))
        # a query with no valid key (fully masked camera) gets no update rather than an average of padding
        return o if any_key is None else o * any_key.to(o.dtype)


def sincos_embedding(n: int, dim: int, device: torch.device | str | None = None) -> torch.Tensor:
    """Fixed 1-D sin-cos position embedding [n, dim] (transformer-style, base 10000)."""
    half = dim // 2
    pos = torch.arange(n, device=device, dtype=torch.float32)[:, None]
    freq = torch.exp(-math.log(10_000.0) * torch.arange(half, device=device, dtype=torch.float32) / max(half, 1))
    emb = torch.cat([torch.sin(pos * freq), torch.cos(pos * freq)], dim=-1)
    return F.pad(emb, (0, dim - 2 * half))


def rope(x: torch.Tensor, positions: torch.Tensor, base: float, pi0: bool = False) -> torch.Tensor:
    """Rotary position embedding in the split-halves (rotate-half) layout, computed in float32.
    x: [B, T, h, hd]; positions: long [B, T]. pi0=True takes the frequencies as pi0 / HF Gemma round them
    (1 / base^(2i/hd)); False keeps base^(-2i/hd) ("legacy" numerics; they differ in the last bit)."""
    hd = x.shape[-1]
    expo = torch.arange(0, hd, 2, device=x.device, dtype=torch.float32) / hd
    inv = 1.0 / (base ** expo) if pi0 else base ** (-expo)  # [hd/2]
    ang = positions.to(torch.float32)[..., None] * inv  # [B, T, hd/2]
    cos, sin = torch.cos(ang)[:, :, None], torch.sin(ang)[:, :, None]
    x32 = x.float()
    x1, x2 = x32[..., : hd // 2], x32[..., hd // 2:]
    return torch.cat([x1 * cos - x2 * sin, x2 * cos + x1 * sin], dim=-1).to(x.dtype)
