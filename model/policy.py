"""ContextFlowPolicy: the parts of Fig. 2 composed, and the API the server and trainer use.

Token blocks in attention order (the paper, Sec. 3): D demo (context expert) -> O current images + text (context) ->
S state (action expert) -> A H noisy action tokens (action expert).
- attention="block_causal": D's per-layer KV is computed once by `encode_demo`; every `sample_actions` computes
  O against the cached D, then S once (S does not see A), then K Euler steps of A against the cached D+O+S.
- attention="demo_obs_joint" (formerly "paper"): D and O are one bidirectional block; the cache holds the
  compressed demo tokens; each call computes the D+O prefix KV once and reuses it for S and all K steps.
`sample_actions_uncached` re-encodes the demo each call (vision on every demo frame, compressors, whole prefix),
which is what the paper's code does. `compute_loss` runs one pass over D+O+S+A with the same masks.
Real-time chunking (rtc.py): per-sample guidance toward the previous chunk's remainder, flow head only; a batch
with any RTC request runs the guided sampler, whose zero-weight rows equal plain sampling bit for bit.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from .batch import Collator, DemoBatch, ObsBatch, TrainBatch
from .cache import DemoCache, KVCache
from .config import ModelConfig, get_config
from .demo import encode_frames
from .experts import ACTION, CONTEXT, JointTransformer
from .layers import ScaledEmbedding
from .normalize import NormStats
from .prior import demo_path, prior_chunk
from .registry import ACTION_HEADS, DEMO_ENCODERS
from .rtc import Guidance, RTCConfig, guided_euler_sample
from .sampling import SamplingConfig
from .text import make_tokenizer
from .vision import VisionEncoder


class NonFiniteActions(FloatingPointError):
    """The one guard against handing a robot NaN: `rows` of a batch came out non-finite. Rows are independent, so
    `actions` [B, H, Da] holds valid answers for every other row (the server's batcher answers those)."""

    def __init__(self, actions: np.ndarray, rows: list[int]) -> None:
        super().__init__(f"model produced non-finite actions in rows {rows} of a batch of {len(actions)}")
        self.actions, self.rows = actions, rows


class ContextFlowPolicy(nn.Module):
    def __init__(self, config: ModelConfig, norm_stats: NormStats | None = None) -> None:
        super().__init__()
        self.config = config
        self.tokenizer = make_tokenizer(config.tokenizer, config.vocab_size)
        self.collator = Collator(config, NormStats.identity(config.state_dim, config.action_dim), self.tokenizer)
        self.set_norm_stats(norm_stats or self.collator.stats)
        c1 = config.context.width
        self.vision = VisionEncoder(config.vision, c1)
        self.demo_encoder = DEMO_ENCODERS[config.variant](config)
        pi0 = config.numerics == "pi0"  # pi0's numerics (config.py): sqrt(width) on text embeddings, (1 + w) norms
        self.text_embed = ScaledEmbedding(config.vocab_size, c1, c1 ** 0.5 if pi0 else 1.0)
        self.transformer = JointTransformer(config.context, config.action, config.rope_base, pi0)
        self.head = ACTION_HEADS[config.head](config)
        self.blocks = (0, 1, 2, 3) if config.attention == "block_causal" else (0, 0, 1, 2)  # of D, O, S, A
        self.set_sampling(SamplingConfig.of_model(config))

    def set_sampling(self, sampling: SamplingConfig) -> None:
        """How sample_actions samples from now on (model/sampling.py; training ignores it)."""
        self.sampling = sampling.check(self.config)

    # ---- plumbing -------------------------------------------------------------------------------------------
    @property
    def device(self) -> torch.device:
        return self.text_embed.weight.device

    @property
    def dtype(self) -> torch.dtype:
        return self.text_embed.weight.dtype

    @property
    def action_expert(self) -> nn.Module:
        """The action expert's layers (where the paper puts LoRA)."""
        return self.transformer.experts[ACTION]

    @property
    def supports_rtc(self) -> bool:
        """Real-time chunking guides the flow sampler; the l1 and diffusion heads have none."""
        return self.head.supports_rtc

    @property
    def norm_stats(self) -> NormStats:
        return self.collator.stats

    def set_norm_stats(self, stats: NormStats) -> None:
        if (stats.state_dim, stats.action_dim) != (self.config.state_dim, self.config.action_dim):
            raise ValueError(f"norm stats dims ({stats.state_dim}, {stats.action_dim}) do not match the model's "
                             f"(state_dim={self.config.state_dim}, action_dim={self.config.action_dim})")
        self.collator.stats = stats

    def make_noise(self, seeds: list[int | None]) -> torch.Tensor:
        """[B, H, pad_dim] standard normal on the action dims, zero on padding (see heads.py); an int seed gives
        the same noise on every device (drawn on CPU)."""
        shape = (self.config.action_horizon, self.config.pad_dim)
        rows = [torch.randn(shape, generator=torch.Generator().manual_seed(s) if s is not None else None)
                for s in seeds]
        return torch.stack(rows).to(self.device) * self.head.real_dims(self.device)

    # ---- the parts ------------------------------------------------------------------------------------------
    def embed_demo(self, demo: DemoBatch) -> tuple[torch.Tensor, torch.Tensor]:
        """-> D tokens [B, N_D, C1], mask [B, N_D]."""
        return self.demo_encoder(demo, self.vision)

    def embed_observation(self, obs: ObsBatch, demo_prompt: torch.Tensor,
                          demo_prompt_mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """-> O tokens [B, C*P + L, C1], mask; an observation without a prompt uses its demo's prompt."""
        b, ncam = obs.image_mask.shape
        img = encode_frames(self.vision, obs.images.flatten(0, 1), obs.image_mask.flatten(), self.config.context.width)
        npatch = img.shape[1]
        img = img.view(b, ncam * npatch, -1)
        img_mask = obs.image_mask[:, :, None].expand(-1, -1, npatch).reshape(b, -1)
        has = obs.has_prompt[:, None]
        ids = torch.where(has, obs.prompt_tokens, demo_prompt)
        tmask = torch.where(has, obs.prompt_mask, demo_prompt_mask)
        return torch.cat([img, self.text_embed(ids)], 1), torch.cat([img_mask, tmask], 1)

    def _encode(self, demo: DemoBatch) -> DemoCache:
        tokens, mask = self.embed_demo(demo)
        cache = DemoCache(self.config.attention, demo.prompt_tokens, demo.prompt_mask, path=self._path(demo))
        if self.config.attention == "demo_obs_joint":
            cache.tokens, cache.token_mask = tokens, mask
        else:
            cache.kv = self._demo_kv(tokens, mask)
        return cache

    def _path(self, demo: DemoBatch) -> torch.Tensor | None:
        """With an action prior: the demos' aligned rows [B, N3, K + P] on config.robot's dims (prior.py); else None."""
        if self.config.action_prior == "none":
            return None
        return demo_path(demo.state, demo.state_mask, demo.actions, demo.action_mask, self.norm_stats,
                         self.config.robot)

    def _prior(self, path: torch.Tensor | None, obs: ObsBatch, sampling: bool = True) -> torch.Tensor | None:
        """The prior chunk [B, H, P] the head samples around (prior.py), or None; training's: the defaults'."""
        if path is None:
            return None
        how = {"dwell_m": self.sampling.dwell_m, "hand_m": self.sampling.track_m(self.config.robot)} if sampling else {}
        return prior_chunk(path, obs.state, self.norm_stats, self.config.action_horizon,
                           self.config.action_prior == "demo_track", layout=self.config.robot, **how).to(self.dtype)

    def _demo_kv(self, tokens: torch.Tensor, mask: torch.Tensor) -> KVCache:
        """Block-causal: block D's per-layer KV, a function of the demo alone (D attends only to itself)."""
        if tokens.shape[1] == 0:  # text_only: an empty block D
            t = self.transformer
            return KVCache.empty(tokens.shape[0], t.depth, t.kv_heads, t.head_dim, tokens.device, tokens.dtype)
        return self.transformer([(tokens, CONTEXT, self.blocks[0])], mask, want_out=[False])[1]

    def _prefix_from_tokens(self, d: torch.Tensor, d_mask: torch.Tensor, o: torch.Tensor,
                            o_mask: torch.Tensor) -> KVCache:
        """KV of D and O computed in one pass (demo_obs_joint; and the re-encoding path)."""
        segs = [(d, CONTEXT, self.blocks[0]), (o, CONTEXT, self.blocks[1])]
        return self.transformer(segs, torch.cat([d_mask, o_mask], 1), want_out=[False, False])[1]

    def _prefix(self, obs: ObsBatch, cache: DemoCache) -> KVCache:
        """KV of D + O + S for one call: computed once, reused by every Euler step."""
        o, o_mask = self.embed_observation(obs, cache.prompt_tokens, cache.prompt_mask)
        if cache.kv is not None:  # block-causal: O attends to the session's cached D
            kv = self.transformer([(o, CONTEXT, self.blocks[1])], o_mask, past=cache.kv, want_out=[False])[1]
        else:
            kv = self._prefix_from_tokens(cache.tokens, cache.token_mask, o, o_mask)
        return self._add_state(obs, kv)

    def _add_state(self, obs: ObsBatch, kv: KVCache) -> KVCache:
        s = self.head.embed_state(obs.state)
        valid = torch.ones(s.shape[:2], dtype=torch.bool, device=s.device)
        return self.transformer([(s, ACTION, self.blocks[2])], valid, past=kv, want_out=[False])[1]

    def _sample(self, prefix: KVCache, noise: torch.Tensor, rtc: list[dict | None] | None = None,
                prior: torch.Tensor | None = None) -> torch.Tensor:
        """-> [B, H, P] normalized actions; with a `prior` the head samples the chunk minus it (prior.py), weighted
        by `correction_scale` (at 0 the head is not run). With RTC the prior first follows the frozen prefix
        (Guidance.inpaint) and the head is guided toward what is left of it (rtc.py)."""
        guide = self._guidance(rtc, noise.shape[0])
        if prior is None:
            return self._sample_head(prefix, noise, guide)
        scale = self.sampling.correction_scale
        prior = prior if guide is None else guide.inpaint(prior)
        return prior if scale == 0 else prior + scale * self._sample_head(
            prefix, noise, None if guide is None else guide.relative_to(prior, scale))

    def _sample_head(self, kv: KVCache, noise: torch.Tensor, guide: Guidance | None) -> torch.Tensor:
        valid = torch.ones(noise.shape[:2], dtype=torch.bool, device=noise.device)
        # once per call, not per step: room for A's keys after the prefix, and A's additive mask (A sees every
        # valid prefix token and all of A)
        start = kv.length
        buf = kv.with_room(noise.shape[1])
        mask = torch.zeros(buf.valid.shape, dtype=self.dtype, device=noise.device)
        mask = mask.masked_fill(~buf.valid, float("-inf"))[:, None, None]  # [B, 1, 1, Tk]

        def predict(x: torch.Tensor, s: torch.Tensor) -> torch.Tensor:  # one Euler step's network call
            a = self.head.embed_actions(x, s)
            (h,), _ = self.transformer([(a, ACTION, self.blocks[3])], valid, past=buf, want_kv=False,
                                       write_at=start, mask=mask)
            return self.head.readout(h)

        if guide is None:
            return self.head.sample(predict, noise, self.sampling.flow_steps)  # [B, H, P] normalized

        def predict_fresh(x: torch.Tensor, s: torch.Tensor) -> torch.Tensor:  # the same step, for autograd:
            a = self.head.embed_actions(x, s)  # A's keys go into a fresh copy of the buffer, not the shared one
            (h,), _ = self.transformer([(a, ACTION, self.blocks[3])], valid, past=kv.with_room(noise.shape[1]),
                                       want_kv=False, write_at=start, mask=mask)
            return self.head.readout(h)

        return guided_euler_sample(predict_fresh, noise, self.sampling.flow_steps, guide,
                                   self.head.real_dims(noise.device))

    def _guidance(self, rtc: list[dict | None] | None, b: int) -> Guidance | None:
        """RTC targets (the executed chunk's, normalized) and weights of a batch; None when no sample asks for RTC
        (the plain sampler runs)."""
        if rtc is None or all(r is None for r in rtc):
            return None
        if len(rtc) != b:
            raise ValueError(f"rtc: expected one entry (or None) per observation ({b}), got {len(rtc)}")
        if not self.supports_rtc:
            raise ValueError(f"rtc: real-time chunking needs the flow head; this model's head is {self.config.head!r}")
        target, rows = self.collator.prev_chunks(rtc)
        target = target.to(self.device)
        defaults = RTCConfig(self.sampling.rtc_beta, self.sampling.rtc_jacobian)
        return Guidance.build(rtc, target, rows, self.head.real_dims(self.device), defaults)

    def _finish(self, x: torch.Tensor) -> np.ndarray:
        actions = self.norm_stats.unnormalize_actions(x.float().cpu().numpy())  # [B, H, Da] robot units
        bad = ~np.isfinite(actions).reshape(len(actions), -1).all(1)
        if bad.any():
            raise NonFiniteActions(actions, np.flatnonzero(bad).tolist())
        return actions

    def _noise(self, noise: torch.Tensor | None, b: int) -> torch.Tensor:
        want = (b, self.config.action_horizon, self.config.pad_dim)
        if noise is None:
            return self.make_noise([None] * b)
        if tuple(noise.shape) != want:
            raise ValueError(f"noise: expected shape {list(want)}, got {list(noise.shape)}")
        return noise.to(self.device, torch.float32) * self.head.real_dims(self.device)

    # ---- the API (docs/INTERFACES.md) -----------------------------------------------------------------------
    @torch.inference_mode()
    def encode_demo(self, demo: dict) -> DemoCache:
        """A demo dict (robot units, subsampled) -> the session's DemoCache on self.device."""
        return self._encode(self.collator.demos([demo]).to(self.device))

    @torch.no_grad()  # not inference_mode: RTC guidance takes a VJP through the Euler steps (rtc.py)
    def sample_actions(self, observations: list[dict], caches: list[DemoCache],
                       noise: torch.Tensor | None = None, rtc: list[dict | None] | None = None) -> np.ndarray:
        """-> float32 [B, H, action_dim] in robot units; caches[i] is observation i's session cache.
        rtc[i] (optional): None, or real-time chunking for observation i: {"prev_actions": f32 [n <= H, Da] robot
        units, "delay": d, "horizon": s (0 <= d <= s <= H), "beta": float (optional), "jacobian": bool (optional)}."""
        if len(observations) != len(caches) or not observations:
            raise ValueError(f"sample_actions: {len(observations)} observations but {len(caches)} caches")
        obs = self.collator.observations(observations).to(self.device)
        cache = DemoCache.stack(caches)
        prefix = self._prefix(obs, cache)
        return self._finish(self._sample(prefix, self._noise(noise, len(observations)), rtc,
                                         self._prior(cache.path, obs)))

    @torch.no_grad()
    def sample_actions_uncached(self, observations: list[dict], demos: list[dict],
                                noise: torch.Tensor | None = None, rtc: list[dict | None] | None = None) -> np.ndarray:
        """Same result as encode_demo + sample_actions, re-encoding every demo in this call (the paper code's way)."""
        if len(observations) != len(demos) or not observations:
            raise ValueError(f"sample_actions_uncached: {len(observations)} observations but {len(demos)} demos")
        db = self.collator.demos(demos).to(self.device)
        obs = self.collator.observations(observations).to(self.device)
        d, d_mask = self.embed_demo(db)
        o, o_mask = self.embed_observation(obs, db.prompt_tokens, db.prompt_mask)
        prefix = self._add_state(obs, self._prefix_from_tokens(d, d_mask, o, o_mask))
        return self._finish(self._sample(prefix, self._noise(noise, len(observations)), rtc,
                                         self._prior(self._path(db), obs)))

    # ---- training -------------------------------------------------------------------------------------------
    def predict_full(self, d: torch.Tensor, d_mask: torch.Tensor, obs: ObsBatch, prompt: torch.Tensor,
                     prompt_mask: torch.Tensor, x: torch.Tensor, s: torch.Tensor,
                     features: dict | None = None) -> torch.Tensor:
        """One pass over D+O+S+A with the block mask (no cache) -> head output [B, H, P]; `features`: see
        compute_loss."""
        o, o_mask = self.embed_observation(obs, prompt, prompt_mask)
        st = self.head.embed_state(obs.state)
        a = self.head.embed_actions(x, s)
        ones = torch.ones(a.shape[0], 1 + a.shape[1], dtype=torch.bool, device=a.device)
        segs = [(d, CONTEXT, self.blocks[0]), (o, CONTEXT, self.blocks[1]), (st, ACTION, self.blocks[2]),
                (a, ACTION, self.blocks[3])]
        want = features is not None
        outs, _ = self.transformer(segs, torch.cat([d_mask, o_mask, ones], 1), want_kv=False,
                                   want_out=[False, want, want, True])
        self._keep_features(features, o, outs[1], outs[2])
        return self.head.readout(outs[3])

    def predict_after_demo(self, demo_kv: KVCache, obs: ObsBatch, prompt: torch.Tensor, prompt_mask: torch.Tensor,
                           x: torch.Tensor, s: torch.Tensor, features: dict | None = None) -> torch.Tensor:
        """Block-causal: one pass over O+S+A attending to block D's KV (the same result as predict_full)."""
        o, o_mask = self.embed_observation(obs, prompt, prompt_mask)
        st = self.head.embed_state(obs.state)
        a = self.head.embed_actions(x, s)
        ones = torch.ones(a.shape[0], 1 + a.shape[1], dtype=torch.bool, device=a.device)
        segs = [(o, CONTEXT, self.blocks[1]), (st, ACTION, self.blocks[2]), (a, ACTION, self.blocks[3])]
        want = features is not None
        outs, _ = self.transformer(segs, torch.cat([o_mask, ones], 1), past=demo_kv, want_kv=False,
                                   want_out=[want, want, True])
        self._keep_features(features, o, outs[0], outs[1])
        return self.head.readout(outs[2])

    def _keep_features(self, features: dict | None, o_in: torch.Tensor, o_out: torch.Tensor | None,
                       s_out: torch.Tensor | None) -> None:
        if features is None:
            return
        ncam, npatch = len(self.config.cameras), self.config.vision.num_patches
        b = o_in.shape[0]
        features["patches"] = o_in[:, :ncam * npatch].reshape(b, ncam, npatch, -1)  # vision tokens [B, C, P, C1]
        features["obs_patches"] = o_out[:, :ncam * npatch].reshape(b, ncam, npatch, -1)  # after D, O [B, C, P, C1]
        features["state"] = s_out[:, 0]  # S's output: has read D and O [B, C2]

    def compute_loss(self, batch: TrainBatch, features: bool = False) -> dict:
        """Training loss of the configured head over a collated batch (see Collator.training):
        {"loss": scalar, "loss_dims": [pad_dim] per action dim, detached}.

        Each demo is encoded once and shared by its samples. Block-causal: its block-D KV too (as a serving
        session's cache), so the transformer runs over D once per demo rather than once per sample.

        `features=True` adds "features", what training-only heads read (train/aux.py; never part of serving):
        "patches" the current images' vision tokens [B, C, P, C1] (P patches row-major), "obs_patches" the same
        tokens after the context expert, having attended to the demo [B, C, P, C1], and "state" block S's output,
        having attended to D and O [B, C2]. O and S do not depend on the noisy actions, so they come from the
        head's one forward pass at no extra cost but the last layer's rows."""
        d, d_mask = self.embed_demo(batch.demos)
        idx = batch.demo_index
        prompt, prompt_mask = batch.demos.prompt_tokens[idx], batch.demos.prompt_mask[idx]
        weight = batch.action_valid[:, :, None].float() * self.head.real_dims(d.device)  # [B, H, P]
        feats = {} if features else None
        if self.config.attention == "block_causal":
            kv = self._demo_kv(d, d_mask).rows(idx)
            predict = lambda x, s: self.predict_after_demo(kv, batch.obs, prompt, prompt_mask,  # noqa: E731
                                                           x, s, feats)
        else:  # demo_obs_joint: D and O are one bidirectional block, so D's KV depends on the observation
            d, d_mask = d[idx], d_mask[idx]
            predict = lambda x, s: self.predict_full(d, d_mask, batch.obs, prompt, prompt_mask, x, s,  # noqa: E731
                                                     feats)
        path = self._path(batch.demos)
        prior = self._prior(None if path is None else path[idx], batch.obs, sampling=False)
        target = batch.actions if prior is None else batch.actions - prior.to(batch.actions.dtype)
        out = self.head.loss(predict, target, weight)
        return out if feats is None else {**out, "features": feats}


def build_policy(config: ModelConfig | str, norm_stats: NormStats | None = None, device: str | torch.device = "cpu",
                 dtype: torch.dtype | None = None, seed: int | None = 0) -> ContextFlowPolicy:
    """A randomly initialized policy (deterministic for an int seed), in eval mode on `device`."""
    cfg = get_config(config) if isinstance(config, str) else config
    with torch.random.fork_rng(devices=[]):
        if seed is not None:
            torch.manual_seed(seed)
        with torch.device(device):  # initialize in place: a paper-size model is never built on the CPU first
            policy = ContextFlowPolicy(cfg, norm_stats)
    policy = policy.to(dtype=dtype) if dtype is not None else policy
    return policy.eval()
