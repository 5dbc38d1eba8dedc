"""Key/value caches and the per-session demo cache.

`KVCache` holds, per layer, the rotated keys and the values of tokens already processed ([B, kv_heads, T, hd]),
their validity [B, T] and the count of valid tokens per row (the next RoPE position). Later blocks attend to all
valid cached tokens, which is exactly what the block-causal mask allows them.

`DemoCache` is what a session keeps after `encode_demo`:
- attention="block_causal": the demo block D's per-layer KV (D attends only to itself, so its KV depends on the
  demo alone);
- attention="demo_obs_joint": the compressed demo tokens (D and O form one block, so their KV depends on the
  observation).
Both hold the demo's prompt tokens, used when an observation comes without a prompt. Token counts are fixed per
config, so caches of different sessions stack into one batch.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch


@dataclass
class KVCache:
    keys: list[torch.Tensor]  # per layer [B, kv_heads, T, hd]
    values: list[torch.Tensor]  # per layer [B, kv_heads, T, hd]
    valid: torch.Tensor  # bool [B, T]
    count: torch.Tensor  # long [B]: valid tokens so far

    @property
    def length(self) -> int:
        return self.valid.shape[1]

    @property
    def nbytes(self) -> int:
        return sum(t.numel() * t.element_size() for t in [*self.keys, *self.values, self.valid, self.count])

    def extend(self, keys: list[torch.Tensor], values: list[torch.Tensor], valid: torch.Tensor) -> "KVCache":
        """A new cache with tokens appended (this one is left untouched: it may be a session's)."""
        return KVCache(
            keys=[torch.cat([a, b], dim=2) for a, b in zip(self.keys, keys)],
            values=[torch.cat([a, b], dim=2) for a, b in zip(self.values, values)],
            valid=torch.cat([self.valid, valid], dim=1),
            count=self.count + valid.sum(1),
        )

    def head(self, n: int) -> "KVCache":
        """The cache of the first n tokens (a view: no copy)."""
        return KVCache([k[:, :, :n] for k in self.keys], [v[:, :, :n] for v in self.values], self.valid[:, :n],
                       self.count - self.valid[:, n:].sum(1))

    def with_room(self, n: int) -> "KVCache":
        """A copy with n valid free slots at the end, for JointTransformer(write_at=self.length)."""
        pad = lambda t: torch.cat([t, t.new_zeros(*t.shape[:2], n, t.shape[3])], dim=2)  # noqa: E731
        ones = torch.ones(self.valid.shape[0], n, dtype=torch.bool, device=self.valid.device)
        return KVCache([pad(k) for k in self.keys], [pad(v) for v in self.values],
                       torch.cat([self.valid, ones], 1), self.count)

    def rows(self, index: torch.Tensor) -> "KVCache":
        """The cache of rows `index` [B'] (rows may repeat; differentiable: training shares a demo's KV)."""
        return KVCache([k[index] for k in self.keys], [v[index] for v in self.values], self.valid[index],
                       self.count[index])

    @staticmethod
    def empty(batch: int, layers: int, kv_heads: int, head_dim: int, device: torch.device,
              dtype: torch.dtype) -> "KVCache":
        z = torch.zeros(batch, kv_heads, 0, head_dim, device=device, dtype=dtype)
        return KVCache([z] * layers, [z] * layers, torch.zeros(batch, 0, dtype=torch.bool, device=device),
                       torch.zeros(batch, dtype=torch.long, device=device))

    @staticmethod
    def cat(caches: list["KVCache"]) -> "KVCache":
        """Stack along the batch dimension (same token count per cache)."""
        return KVCache(
            keys=[torch.cat(ks, 0) for ks in zip(*(c.keys for c in caches))],
            values=[torch.cat(vs, 0) for vs in zip(*(c.values for c in caches))],
            valid=torch.cat([c.valid for c in caches], 0),
            count=torch.cat([c.count for c in caches], 0),
        )


@dataclass
class DemoCache:
    attention: str  # "block_causal" | "demo_obs_joint"
    prompt_tokens: torch.Tensor  # long [B, L]: the demo's prompt (fallback for observations without one)
    prompt_mask: torch.Tensor  # bool [B, L]
    kv: KVCache | None = None  # block_causal: block D's per-layer KV
    tokens: torch.Tensor | None = None  # demo_obs_joint: compressed demo tokens [B, N_D, C1]
    token_mask: torch.Tensor | None = None  # demo_obs_joint: bool [B, N_D]
    path: torch.Tensor | None = None  # action_prior="demo_path": the demo's aligned rows f32 [B, N3, K + P] (prior.py)

    @property
    def batch_size(self) -> int:
        return self.prompt_tokens.shape[0]

    @property
    def device(self) -> torch.device:
        return self.prompt_tokens.device

    def tensors(self) -> list[torch.Tensor]:
        """Every tensor this cache holds (what `map_tensors` visits, in the same order)."""
        out = [self.prompt_tokens, self.prompt_mask]
        out += [t for t in (self.tokens, self.token_mask, self.path) if t is not None]
        if self.kv is not None:
            out += [*self.kv.keys, *self.kv.values, self.kv.valid, self.kv.count]
        return out

    def map_tensors(self, fn: Callable[[torch.Tensor], torch.Tensor]) -> "DemoCache":
        """A cache of fn(t) for every tensor t (e.g. moved into a server's memory pool); same shapes expected."""
        kv = self.kv
        if kv is not None:
            kv = KVCache([fn(k) for k in kv.keys], [fn(v) for v in kv.values], fn(kv.valid), fn(kv.count))
        maybe = lambda t: None if t is None else fn(t)  # noqa: E731
        return DemoCache(self.attention, fn(self.prompt_tokens), fn(self.prompt_mask), kv, maybe(self.tokens),
                         maybe(self.token_mask), maybe(self.path))

    @property
    def nbytes(self) -> int:
        """Bytes held on the device (what a server's cache budget counts)."""
        tensors = [self.prompt_tokens, self.prompt_mask]
        tensors += [t for t in (self.tokens, self.token_mask, self.path) if t is not None]
        n = sum(t.numel() * t.element_size() for t in tensors)
        return n + (self.kv.nbytes if self.kv is not None else 0)

    @staticmethod
    def stack(caches: list["DemoCache"]) -> "DemoCache":
        """One batched cache from per-session caches (a cache may repeat)."""
        if not caches:
            raise ValueError("caches: need at least one DemoCache")
        modes = {c.attention for c in caches}
        if len(modes) != 1:
            raise ValueError(f"caches: mixed attention modes {sorted(modes)}")
        if len(caches) == 1:
            return caches[0]
        first = caches[0]
        cat = lambda name: torch.cat([getattr(c, name) for c in caches], 0)  # noqa: E731
        return DemoCache(
            attention=first.attention,
            prompt_tokens=cat("prompt_tokens"),
            prompt_mask=cat("prompt_mask"),
            kv=KVCache.cat([c.kv for c in caches]) if first.kv is not None else None,
            tokens=cat("tokens") if first.tokens is not None else None,
            token_mask=cat("token_mask") if first.token_mask is not None else None,
            path=cat("path") if first.path is not None else None,
        )
