"""Block D: the demonstration as a fixed number of context tokens (paper Eq. context_concat).

One `DemoEncoder` subclass per variant, registered by name in model/registry.py (`ModelConfig.variant`):
contextflow (`CompressedDemo`): per camera, the image compressor (shared by all cameras) over F frames x P patch
  tokens -> N_q tokens; state and action compressors over the N2 states / N3 actions (Linear(P -> width) first)
  -> N_q tokens each: T_context = [Z_img(cam 1); ...; Z_img(cam C); Z_state; Z_action].
plain (`PlainDemo`, ContextFlow-Plain, no compressors): every demo frame's patch tokens average-pooled to
  `plain_tokens_per_frame`, and states/actions subsampled to N_q rows, each linearly projected; fixed sin-cos
  positions within each modality.
text_only (`TextOnlyDemo`): no demo tokens.
Masked frames are not run through the vision encoder; a camera with no valid frame yields masked tokens.
"""

from __future__ import annotations

from typing import ClassVar

import torch
import torch.nn.functional as F
from torch import nn

from .batch import DemoBatch
from .compressor import Compressor
from .config import ModelConfig
from .layers import sincos_embedding
from .vision import VisionEncoder


def encode_frames(vision: VisionEncoder, images: torch.Tensor, mask: torch.Tensor, width: int) -> torch.Tensor:
    """images uint8 [N, H, W, 3], mask bool [N] -> tokens [N, P, width] (zeros where masked; not computed)."""
    out = torch.zeros(images.shape[0], vision.cfg.num_patches, width, device=images.device,
                      dtype=vision.projector.weight.dtype)
    idx = mask.nonzero().squeeze(1)
    if idx.numel():
        out[idx] = vision(images[idx]).to(out.dtype)  # autocast may hand back bf16 tokens
    return out


class DemoEncoder(nn.Module):
    """A demo batch -> block D. `parts`: report row -> this module's parameter prefixes (contextflow-model-info and
    the pi0 import report count them); `shard_units`: the submodules FSDP shards as one unit each."""

    parts: ClassVar[dict[str, tuple[str, ...]]] = {}

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg

    @staticmethod
    def num_tokens(cfg: ModelConfig) -> int:
        """Token count of block D (fixed per config, so caches of different sessions stack)."""
        raise NotImplementedError

    def encode(self, demo: DemoBatch, vision: VisionEncoder) -> tuple[torch.Tensor, torch.Tensor]:
        """-> demo tokens [B, N_D, C1], mask bool [B, N_D]."""
        raise NotImplementedError

    def forward(self, demo: DemoBatch, vision: VisionEncoder) -> tuple[torch.Tensor, torch.Tensor]:
        return self.encode(demo, vision)

    def shard_units(self) -> list[nn.Module]:
        return []

    def _frames(self, demo: DemoBatch, vision: VisionEncoder) -> torch.Tensor:
        """Every demo frame's patch tokens [B*C*F, P, C1]."""
        return encode_frames(vision, demo.images.flatten(0, 2), demo.frame_mask.flatten(), self.cfg.context.width)


class CompressedDemo(DemoEncoder):
    parts = {"image compressor": ("image_compressor.",), "state compressor": ("state_compressor.",),
             "action compressor": ("action_compressor.",)}

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__(cfg)
        c1, p = cfg.context.width, cfg.pad_dim
        self.image_compressor = Compressor(cfg.image_compressor, c1, c1)
        self.state_compressor = Compressor(cfg.state_compressor, p, c1)
        self.action_compressor = Compressor(cfg.action_compressor, p, c1)

    @staticmethod
    def num_tokens(cfg: ModelConfig) -> int:
        return (len(cfg.cameras) * cfg.image_compressor.queries + cfg.state_compressor.queries
                + cfg.action_compressor.queries)

    def encode(self, demo: DemoBatch, vision: VisionEncoder) -> tuple[torch.Tensor, torch.Tensor]:
        cfg, c1 = self.cfg, self.cfg.context.width
        b, ncam, nf = demo.frame_mask.shape
        frames = self._frames(demo, vision)
        npatch = frames.shape[1]
        x = frames.view(b * ncam, nf * npatch, c1)  # per camera: all frames' patch tokens in one sequence
        m = demo.frame_mask.view(b * ncam, nf, 1).expand(-1, -1, npatch).reshape(b * ncam, nf * npatch)
        z_img = self.image_compressor(x, m).view(b, ncam * cfg.image_compressor.queries, c1)
        m_img = demo.frame_mask.any(-1, keepdim=True).expand(-1, -1, cfg.image_compressor.queries)
        z_state = self.state_compressor(demo.state.to(x.dtype), demo.state_mask)
        z_action = self.action_compressor(demo.actions.to(x.dtype), demo.action_mask)
        tokens = torch.cat([z_img, z_state, z_action], dim=1)
        mask = torch.cat([m_img.reshape(b, -1),
                          demo.state_mask.any(-1, keepdim=True).expand(-1, cfg.state_compressor.queries),
                          demo.action_mask.any(-1, keepdim=True).expand(-1, cfg.action_compressor.queries)], 1)
        return tokens, mask

    def shard_units(self) -> list[nn.Module]:
        return [self.image_compressor, self.state_compressor, self.action_compressor]


class PlainDemo(DemoEncoder):
    parts = {"plain demo projections": ("state_proj.", "action_proj.")}

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__(cfg)
        c1, p = cfg.context.width, cfg.pad_dim
        self.state_proj = nn.Linear(p, c1)
        self.action_proj = nn.Linear(p, c1)

    @staticmethod
    def num_tokens(cfg: ModelConfig) -> int:
        # pooled patch tokens of every demo frame + states/actions subsampled to `queries` rows each
        return (len(cfg.cameras) * cfg.demo_frames * cfg.plain_tokens_per_frame
                + cfg.state_compressor.queries + cfg.action_compressor.queries)

    def encode(self, demo: DemoBatch, vision: VisionEncoder) -> tuple[torch.Tensor, torch.Tensor]:
        cfg, c1 = self.cfg, self.cfg.context.width
        b, ncam, nf = demo.frame_mask.shape
        frames = self._frames(demo, vision)
        gh, gw = vision.grid
        side = int(round(cfg.plain_tokens_per_frame ** 0.5))
        pooled = F.adaptive_avg_pool2d(frames.transpose(1, 2).reshape(-1, c1, gh, gw), side)  # [N, C1, s, s]
        pooled = pooled.flatten(2).transpose(1, 2).reshape(b * ncam, nf * side * side, c1)
        pooled = pooled + sincos_embedding(pooled.shape[1], c1, pooled.device).to(pooled.dtype)
        m_img = demo.frame_mask.view(b * ncam, nf, 1).expand(-1, -1, side * side).reshape(b, -1)
        parts, masks = [pooled.reshape(b, -1, c1)], [m_img]
        for rows, rmask, proj, n in ((demo.state, demo.state_mask, self.state_proj, cfg.state_compressor.queries),
                                     (demo.actions, demo.action_mask, self.action_proj,
                                      cfg.action_compressor.queries)):
            idx = torch.linspace(0, rows.shape[1] - 1, n, device=rows.device).long()
            tok = proj(rows[:, idx].to(pooled.dtype))
            parts.append(tok + sincos_embedding(n, c1, tok.device).to(tok.dtype))
            masks.append(rmask[:, idx])
        return torch.cat(parts, 1), torch.cat(masks, 1)


class TextOnlyDemo(DemoEncoder):
    @staticmethod
    def num_tokens(cfg: ModelConfig) -> int:
        return 0

    def encode(self, demo: DemoBatch, vision: VisionEncoder) -> tuple[torch.Tensor, torch.Tensor]:
        b, dev = demo.frame_mask.shape[0], demo.state.device
        return (torch.zeros(b, 0, self.cfg.context.width, device=dev, dtype=vision.projector.weight.dtype),
                torch.zeros(b, 0, dtype=torch.bool, device=dev))
