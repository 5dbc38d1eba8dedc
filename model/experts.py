"""The two experts and their one joint attention (paper Sec. 3; Gemma-style, as pi0).

The context expert (width C1) processes demo + observation + text tokens, the action expert (width C2) the state
and noisy action tokens. Each expert has its own norms, projections and MLPs; per layer, the queries, keys and
values of all tokens are concatenated and one attention runs over the whole sequence (multi-query: 1 KV head).
RoPE positions are the cumulative count of valid tokens. With `pi0=True` (ModelConfig.numerics "pi0") the norms are
Gemma's x * (1 + w) and the RoPE frequencies are rounded as pi0's: one expert's layers then compute what pi0's
Gemma expert computes with the same weights (tests/test_pi0_import.py checks it against HF transformers).

Masks: every token carries a block id (D=0, O=1, S=2, A=3 block-causal; D+O=0, S=1, A=2 in "paper" mode);
token i may attend to token j iff block(j) <= block(i) and j is valid. Tokens already in a `KVCache` belong to
earlier blocks, so they are visible wherever valid: running the blocks one call at a time with a cache computes
exactly what one call over the whole sequence computes.
"""

from __future__ import annotations

import torch
from torch import nn

from .cache import KVCache
from .config import ExpertConfig
from .layers import GatedMLP, RMSNorm, attention, guard_rows, rope

CONTEXT, ACTION = 0, 1  # expert index of a segment


def _cat(xs: list[torch.Tensor]) -> torch.Tensor:
    return xs[0] if len(xs) == 1 else torch.cat(xs, 1)  # one segment (an Euler step): no copy


class ExpertLayer(nn.Module):
    def __init__(self, cfg: ExpertConfig, pi0: bool = False) -> None:
        super().__init__()
        self.input_norm = RMSNorm(cfg.width, offset=pi0)
        self.q = nn.Linear(cfg.width, cfg.heads * cfg.head_dim, bias=False)
        self.k = nn.Linear(cfg.width, cfg.kv_heads * cfg.head_dim, bias=False)
        self.v = nn.Linear(cfg.width, cfg.kv_heads * cfg.head_dim, bias=False)
        self.o = nn.Linear(cfg.heads * cfg.head_dim, cfg.width, bias=False)
        self.post_norm = RMSNorm(cfg.width, offset=pi0)
        self.mlp = GatedMLP(cfg.width, cfg.mlp)


class Expert(nn.Module):
    def __init__(self, cfg: ExpertConfig, pi0: bool = False) -> None:
        super().__init__()
        self.cfg = cfg
        self.layers = nn.ModuleList(ExpertLayer(cfg, pi0) for _ in range(cfg.depth))
        self.final_norm = RMSNorm(cfg.width, offset=pi0)


def block_mask(blocks: torch.Tensor, valid: torch.Tensor, past_valid: torch.Tensor | None) -> torch.Tensor:
    """bool [B, T, T_past + T]: blocks long [T], valid bool [B, T], past_valid bool [B, T_past]."""
    new = (blocks[None, :, None] >= blocks[None, None, :]) & valid[:, None, :]  # [B, T, T]
    if past_valid is not None and past_valid.shape[1]:
        new = torch.cat([past_valid[:, None, :].expand(-1, blocks.shape[0], -1), new], dim=2)
    return guard_rows(new)[0]  # an invalid token with nothing to see attends anywhere; nobody attends to it


class JointTransformer(nn.Module):
    def __init__(self, context: ExpertConfig, action: ExpertConfig, rope_base: float, pi0: bool = False) -> None:
        super().__init__()
        self.experts = nn.ModuleList([Expert(context, pi0), Expert(action, pi0)])
        self.rope_base, self.pi0 = rope_base, pi0
        self.depth = context.depth
        self.heads, self.kv_heads, self.head_dim = context.heads, context.kv_heads, context.head_dim

    def forward(
        self,
        segments: list[tuple[torch.Tensor, int, int]],  # (tokens [B, T_i, C_expert], expert, block id)
        valid: torch.Tensor,  # bool [B, sum T_i]
        past: KVCache | None = None,
        want_kv: bool = True,
        want_out: list[bool] | None = None,
        write_at: int | None = None,
        mask: torch.Tensor | None = None,
    ) -> tuple[list[torch.Tensor | None], KVCache | None]:
        """Run all layers over new tokens, attending to `past` too.

        Returns each segment's final-normed output (None where not wanted) and, with want_kv, the cache
        `past + these tokens` (past itself is not modified).
        Fast path for repeated calls (Euler steps): `past` has free slots from `write_at` on (KVCache.with_room)
        and the new keys/values are written there in place instead of concatenated; `mask` [B, 1, T, Tk] may be
        precomputed (bool, or additive in the model dtype).
        """
        want_out = want_out or [True] * len(segments)
        lens = [s[0].shape[1] for s in segments]
        device = segments[0][0].device
        blocks = torch.cat([torch.full((n,), blk, dtype=torch.long, device=device)
                            for n, (_, _, blk) in zip(lens, segments)])
        start = past.count if past is not None else torch.zeros(valid.shape[0], dtype=torch.long, device=device)
        positions = (start[:, None] + valid.long().cumsum(1) - 1).clamp(min=0)  # [B, T]
        if write_at is not None and (want_kv or past is None):
            raise ValueError("write_at needs a past with room and want_kv=False")
        if mask is None:
            past_valid = None if past is None else past.valid[:, :write_at] if write_at is not None else past.valid
            mask = block_mask(blocks, valid, past_valid)[:, None]  # [B, 1, T, Tk]
        # in the last layer only rows whose outputs are wanted need attention/MLP
        rows = torch.cat([torch.full((n,), w, dtype=torch.bool, device=device) for n, w in zip(lens, want_out)])
        last_mask = mask if all(want_out) else mask[:, :, rows]

        hidden = [s[0] for s in segments]
        new_k, new_v = [], []
        for li in range(self.depth):
            last = li == self.depth - 1
            layers = [self.experts[e].layers[li] for _, e, _ in segments]
            normed = [layer.input_norm(h) for layer, h in zip(layers, hidden)]
            b = valid.shape[0]
            k = _cat([layer.k(x) for layer, x in zip(layers, normed)])
            v = _cat([layer.v(x) for layer, x in zip(layers, normed)])
            k = rope(k.view(b, -1, self.kv_heads, self.head_dim), positions, self.rope_base, self.pi0).transpose(1, 2)
            v = v.view(b, -1, self.kv_heads, self.head_dim).transpose(1, 2)  # [B, kvh, T, hd]
            new_k.append(k)
            new_v.append(v)
            if last and not any(want_out):  # only the cache is wanted (e.g. block D at encode_demo)
                hidden = [None] * len(hidden)
                break
            q = _cat([layer.q(x) for layer, x, w in zip(layers, normed, want_out) if w or not last])
            q_pos = positions[:, rows] if last else positions
            q = rope(q.view(b, -1, self.heads, self.head_dim), q_pos, self.rope_base, self.pi0).transpose(1, 2)
            if write_at is not None:
                past.keys[li][:, :, write_at:write_at + k.shape[2]] = k
                past.values[li][:, :, write_at:write_at + k.shape[2]] = v
                k, v = past.keys[li], past.values[li]
            elif past is not None and past.length:
                k = torch.cat([past.keys[li], k], dim=2)
                v = torch.cat([past.values[li], v], dim=2)
            o = attention(q, k, v, last_mask if last else mask, enable_gqa=self.kv_heads != self.heads)
            o = o.transpose(1, 2).reshape(b, o.shape[2], -1)  # [B, Tq, heads*hd]
            pieces = iter(o.split([n for n, w in zip(lens, want_out) if w or not last], dim=1))
            for i, layer in enumerate(layers):
                if last and not want_out[i]:
                    hidden[i] = None
                    continue
                h = hidden[i] + layer.o(next(pieces))
                hidden[i] = h + layer.mlp(layer.post_norm(h))
        outs = [self.experts[e].final_norm(h) if w else None
                for h, (_, e, _), w in zip(hidden, segments, want_out)]
        kv = None
        if want_kv:
            if past is None:
                past = KVCache.empty(valid.shape[0], self.depth, self.kv_heads, self.head_dim, device,
                                     new_k[0].dtype)
            kv = past.extend(new_k, new_v, valid)
        return outs, kv
