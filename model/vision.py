"""Vision encoder: a ViT with SigLIP So400m/14 shapes for `paper`, a small patch encoder for the CPU presets.

Tokens come from a stem: `patch` (one linear map of each patch's pixels, as ViTs and SigLIP do), `conv` (log2(patch)
stride-2 3x3 convolutions with GroupNorm, the early-convolution stem that ViTs trained from scratch on little data
localize better with: each token then sees its patch through a hierarchy of small filters, not one 8x8 template), or
`patch_conv` (both, summed, the conv stem's last layer starting at zero: a trained `patch` encoder extended by it
answers exactly as before until it trains, so the conv stem can be tried from trained weights, not only from scratch).

Pixels come in as uint8 [N, H, W, 3]; they are scaled to [-1, 1] (SigLIP's convention) here, so serving and
training share one conversion. Output tokens are projected to the context expert's width (PaliGemma's
multimodal projector), and the same tokens feed block O (current images) and the image compressor (demo frames).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from .config import VisionConfig
from .layers import MLP, Attention


class ViTBlock(nn.Module):
    def __init__(self, cfg: VisionConfig) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(cfg.width, eps=1e-6)
        self.attn = Attention(cfg.width, cfg.heads)
        self.norm2 = nn.LayerNorm(cfg.width, eps=1e-6)
        self.mlp = MLP(cfg.width, cfg.mlp)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.norm1(x))
        return x + self.mlp(self.norm2(x))


class ConvStem(nn.Module):
    """Pixels [N, 3, H, W] -> [N, width, H / patch, W / patch] through log2(patch) stride-2 3x3 convolutions."""

    def __init__(self, width: int, patch: int, zero_out: bool = False) -> None:
        super().__init__()
        steps = int(round(math.log2(patch)))
        chans = [3] + [max(16, width >> (steps - i)) for i in range(1, steps)] + [width]
        layers: list[nn.Module] = []
        for i in range(steps):
            layers.append(nn.Conv2d(chans[i], chans[i + 1], kernel_size=3, stride=2, padding=1))
            if i < steps - 1:
                layers += [nn.GroupNorm(min(8, chans[i + 1]), chans[i + 1]), nn.GELU()]
        self.net = nn.Sequential(*layers)
        if zero_out:  # beside a patch map (`patch_conv`): adds nothing until it trains
            nn.init.zeros_(layers[-1].weight)
            nn.init.zeros_(layers[-1].bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class VisionEncoder(nn.Module):
    def __init__(self, cfg: VisionConfig, out_dim: int) -> None:
        super().__init__()
        self.cfg = cfg
        if "patch" in cfg.stem:  # the attribute keeps its name: SigLIP's weights (model/pi0.py) and older checkpoints
            self.patch_embed = nn.Conv2d(3, cfg.width, kernel_size=cfg.patch, stride=cfg.patch)
        if "conv" in cfg.stem:
            self.stem = ConvStem(cfg.width, cfg.patch, zero_out=cfg.stem == "patch_conv")
        self.pos_embed = nn.Parameter(torch.randn(1, cfg.num_patches, cfg.width) * 0.02)  # learned, as SigLIP
        self.blocks = nn.ModuleList(ViTBlock(cfg) for _ in range(cfg.depth))
        self.norm = nn.LayerNorm(cfg.width, eps=1e-6)
        self.projector = nn.Linear(cfg.width, out_dim)

    @property
    def grid(self) -> tuple[int, int]:
        return self.cfg.image_size[0] // self.cfg.patch, self.cfg.image_size[1] // self.cfg.patch

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """images: uint8 [N, H, W, 3] -> tokens [N, P, out_dim] (P patches, row-major)."""
        dtype = self.pos_embed.dtype
        x = images.permute(0, 3, 1, 2).to(dtype) * (2.0 / 255.0) - 1.0  # [N, 3, H, W] in [-1, 1]
        if self.cfg.stem == "conv":
            y = self.stem(x)
        else:
            y = self.patch_embed(x)
            if self.cfg.stem == "patch_conv":
                y = y + self.stem(x)
        x = y.flatten(2).transpose(1, 2) + self.pos_embed  # [N, P, width]
        for block in self.blocks:
            x = block(x)
        return self.projector(self.norm(x))
