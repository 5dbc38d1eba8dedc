"""Multimodal context compressors (paper Sec. 3, "learnable context compressors"; perceiver-style).

N_q learnable queries Z_0 (std 0.02) are refined by `layers` layers that alternate
cross-attention (even layers: Z attends to the inputs X; separate norms for queries and inputs) and
self-attention + MLP (odd layers), each sub-layer pre-norm with a residual. A fixed sin-cos position embedding
is added to the inputs; padded inputs are masked; a fully masked input (a missing camera) leaves the queries
unchanged instead of producing NaN.
"""

from __future__ import annotations

import torch
from torch import nn

from .config import CompressorConfig
from .layers import MLP, Attention, sincos_embedding


class CrossAttentionLayer(nn.Module):
    def __init__(self, cfg: CompressorConfig) -> None:
        super().__init__()
        self.norm_q = nn.LayerNorm(cfg.width)
        self.norm_x = nn.LayerNorm(cfg.width)
        self.attn = Attention(cfg.width, cfg.heads)

    def forward(self, z: torch.Tensor, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        # mask: [B, S] input validity -> [B, Nq, S]
        m = mask[:, None, :].expand(-1, z.shape[1], -1)
        return z + self.attn(self.norm_q(z), self.norm_x(x), m)


class SelfAttentionLayer(nn.Module):
    def __init__(self, cfg: CompressorConfig) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(cfg.width)
        self.attn = Attention(cfg.width, cfg.heads)
        self.norm2 = nn.LayerNorm(cfg.width)
        self.mlp = MLP(cfg.width, cfg.mlp_ratio * cfg.width)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        z = z + self.attn(self.norm1(z))
        return z + self.mlp(self.norm2(z))


class Compressor(nn.Module):
    """[B, S, in_dim] inputs (+ bool [B, S] mask) -> [B, N_q, out_dim] compressed tokens."""

    def __init__(self, cfg: CompressorConfig, in_dim: int, out_dim: int) -> None:
        super().__init__()
        self.cfg = cfg
        self.in_proj = nn.Linear(in_dim, cfg.width) if in_dim != cfg.width else nn.Identity()
        self.queries = nn.Parameter(torch.randn(cfg.queries, cfg.width) * 0.02)
        self.layers = nn.ModuleList(
            CrossAttentionLayer(cfg) if i % 2 == 0 else SelfAttentionLayer(cfg) for i in range(cfg.layers))
        self.norm = nn.LayerNorm(cfg.width)
        self.out_proj = nn.Linear(cfg.width, out_dim)

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        b, s, _ = x.shape
        x = self.in_proj(x) + sincos_embedding(s, self.cfg.width, x.device).to(x.dtype)  # [B, S, width]
        z = self.queries.to(x.dtype).expand(b, -1, -1)  # [B, Nq, width]
        for layer in self.layers:
            z = layer(z, x, mask) if isinstance(layer, CrossAttentionLayer) else layer(z)
        return self.out_proj(self.norm(z))
