"""Model configuration: every hyperparameter in one dataclass, the presets as plain data.

Presets
- `paper`: the paper's sizes (Sec. 3, Supp. S1): SigLIP So400m/14-shaped ViT (224 px -> 256 tokens per camera),
  context expert 2048/18/4096, action expert 1024/18/4096, 8 heads, 1 KV head, head dim 256, PaliGemma vocab.
- `cpu`: trains the in-context benchmark on a 2-core CPU (64x64 images as 64 patch tokens; times: docs/RESULTS.md).
- `cpu_conv`: `cpu` whose image tokens come from a convolutional stem (model/vision.py) instead of one linear map.
- `tiny`: tests and server smoke runs.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Any

from ..robots import Layout, RobotLayout, layout_from_dict, legacy_layout

# "block_causal": D -> O -> S -> A, each block attends to itself and the earlier ones (the demo's KV is cached);
# "demo_obs_joint": D and O one bidirectional block, then S -> A (as the official code runs it)
ATTENTION_MODES = ("block_causal", "demo_obs_joint")
ATTENTION_ALIASES = {"paper": "demo_obs_joint"}  # old names, still read (config.json files, flags) and mapped
NUMERICS = ("pi0", "legacy")
VISION_STEMS = ("patch", "conv", "patch_conv")
# the variants (demo encoders) and heads are the keys of model/registry.py's DEMO_ENCODERS and ACTION_HEADS

# Levers that did not pay (docs/RESULTS.md, History), deleted with their code: the last commit that had them.
RETIRED_AT = "4530671"
# ModelConfig fields retired so, each with the value at which it did nothing: a config.json carrying that value
# loads (the field is dropped); any other value asked for the lever, and is refused
RETIRED_MODEL_FIELDS = {
    "object_cues": False,  # block S's estimate of where the demo's object is, fed to the action tokens (model/cues.py)
    "cue_readout": False,  # the cues also into the readout (model/cues.py CueReadout)
    "blind_actions": False,  # sampling with the current scene hidden from the action tokens
    "cue_source": "estimate",  # "demo": the cues from the demo's own grasp and release points (demo anchors)
}
# Sampling knobs an older config.json holds: training never read them, so they moved to sampling.json
# (model/sampling.py). load_checkpoint reads their value as the sampling default; ModelConfig drops them.
MOVED_TO_SAMPLING = ("correction_scale",)


def drop_retired(d: dict[str, Any], retired: dict[str, Any], what: str) -> dict[str, Any]:
    """`d` without the `retired` fields ({field: its no-op value}) where they hold that value; a retired field with
    any other value asks for a deleted lever: ValueError naming it and the commit that still has it."""
    asked = {k: d[k] for k in retired if k in d and d[k] != retired[k]}
    if asked:
        raise ValueError(f"{what}: {asked} asks for a lever that did not pay and was deleted (docs/RESULTS.md, "
                         f"History); expected {({k: retired[k] for k in asked})} or the fields absent. The code "
                         f"that ran it: git checkout {RETIRED_AT}")
    return {k: v for k, v in d.items() if k not in retired}


def canonical_attention(mode: str) -> str:
    """An attention mode's current name (an old one, e.g. "paper", mapped; anything else as it is)."""
    return ATTENTION_ALIASES.get(mode, mode)


@dataclass(frozen=True)
class VisionConfig:
    """ViT over one camera image; tokens are projected to the context expert's width."""

    image_size: tuple[int, int] = (224, 224)  # (H, W)
    patch: int = 14
    width: int = 1152
    depth: int = 27
    mlp: int = 4304
    heads: int = 16
    stem: str = "patch"  # "patch" (SigLIP's linear map) | "conv" (stride-2 convolutions) | "patch_conv" (vision.py)

    @property
    def num_patches(self) -> int:
        return (self.image_size[0] // self.patch) * (self.image_size[1] // self.patch)


@dataclass(frozen=True)
class ExpertConfig:
    """One Gemma-style expert. Both experts must share heads/kv_heads/head_dim (one joint attention)."""

    width: int
    depth: int
    mlp: int
    heads: int = 8
    kv_heads: int = 1
    head_dim: int = 256


@dataclass(frozen=True)
class CompressorConfig:
    """Perceiver-style compressor: `layers` alternate cross-attn (even) and self-attn + MLP (odd)."""

    layers: int
    width: int
    queries: int = 32
    heads: int = 8
    mlp_ratio: int = 4


@dataclass(frozen=True)
class ModelConfig:
    preset: str = "custom"
    cameras: tuple[str, ...] = ("image", "wrist_image")
    state_dim: int = 8  # robot dims, un-padded
    action_dim: int = 7
    pad_dim: int = 32  # states and actions are zero-padded to this width inside the model
    action_horizon: int = 50  # H
    flow_steps: int = 10  # K Euler steps (also DDIM steps for the diffusion head)
    attention: str = "block_causal"  # "block_causal" (D -> O -> S -> A) | "demo_obs_joint" (D+O one block)
    variant: str = "contextflow"  # demo encoder (model/registry.py): "contextflow" | "plain" | "text_only"
    head: str = "flow"  # action head (model/registry.py): "flow" | "l1" | "diffusion"
    demo_frames: int = 8  # N1
    demo_states: int = 128  # N2
    demo_actions: int = 128  # N3
    max_text_tokens: int = 48
    tokenizer: str = "byte"  # "byte" or a path to a SentencePiece .model (pi0's prompt format, model/text.py)
    vocab_size: int = 257_152
    rope_base: float = 10_000.0
    # "pi0": the numerics of pi0's PyTorch model, so weights imported from pi0 (model/pi0.py) mean what they meant
    #   there: RMSNorm x * (1 + w) in fp32 with w initialized to 0, text embeddings scaled by sqrt(context width)
    #   (image tokens are not), RoPE frequencies 1 / base^(2i/d), time embedding of the noise level t = 1 - s
    #   in float64. "legacy": what the model computed before (RMSNorm x * w with w initialized to 1, unscaled text
    #   embeddings, base^(-2i/d), time embedding of s in float32): a config.json without this key is legacy.
    numerics: str = "pi0"
    flow_beta: tuple[float, float] = (1.5, 1.0)  # Beta(a, b) of the noise level t = 1 - s (see flow.py)
    diffusion_train_steps: int = 100  # DDPM steps of the `diffusion` head
    plain_tokens_per_frame: int = 4  # `plain`: patch tokens of a demo frame average-pooled to this many
    action_prior: str = "none"  # "demo_path": the head models the chunk minus the demo's actions from here (prior.py);
    #   "demo_track": the same prior, plus a correction back onto the demo's path (`robot`'s hand-delta actions)
    robot: Layout | None = None  # the robot's layout (robots/layout.py): which state dims are the hand, its
    #   rotation and fingers, how actions move it (a hand's), or which are each arm's joints (ALOHA's); the action
    #   prior needs a hand's. None: undeclared
    vision: VisionConfig = field(default_factory=VisionConfig)
    context: ExpertConfig = field(default_factory=lambda: ExpertConfig(2048, 18, 4096))
    action: ExpertConfig = field(default_factory=lambda: ExpertConfig(1024, 18, 4096))
    image_compressor: CompressorConfig = field(default_factory=lambda: CompressorConfig(4, 1024))
    state_compressor: CompressorConfig = field(default_factory=lambda: CompressorConfig(2, 1024))
    action_compressor: CompressorConfig = field(default_factory=lambda: CompressorConfig(2, 1024))

    def __post_init__(self) -> None:
        def need(ok: bool, what: str) -> None:
            if not ok:
                raise ValueError(f"ModelConfig: {what}")

        from .prior import ACTION_PRIORS
        from .registry import ACTION_HEADS, DEMO_ENCODERS  # here: the registered classes import this module

        object.__setattr__(self, "attention", canonical_attention(self.attention))  # frozen: set once, here
        need(self.attention in ATTENTION_MODES, f"attention must be one of {ATTENTION_MODES}, got {self.attention!r}")
        need(self.variant in DEMO_ENCODERS, f"variant must be one of {tuple(DEMO_ENCODERS)}, got {self.variant!r}")
        need(self.head in ACTION_HEADS, f"head must be one of {tuple(ACTION_HEADS)}, got {self.head!r}")
        need(self.action_prior in ACTION_PRIORS,
             f"action_prior must be one of {ACTION_PRIORS}, got {self.action_prior!r}")
        need(self.action_prior == "none" or self.variant != "text_only",
             "action_prior reads the demo's actions; variant='text_only' sees no demo")
        need(self.action_prior == "none" or self.robot is not None,
             f"action_prior {self.action_prior!r} aligns the demo on the robot's hand (or joints) and fingers: robot "
             f"expected, a layout declaring which state dims those are (robots/layout.py), got none (state_dim "
             f"{self.state_dim}, action_dim {self.action_dim})")
        if self.robot is not None:
            need(isinstance(self.robot, Layout), f"robot must be a RobotLayout or JointLayout, got "
                                                 f"{type(self.robot).__name__}")
            try:
                self.robot.check(self.state_dim, self.action_dim)
            except ValueError as e:
                need(False, f"robot: {e}")
        need(self.numerics in NUMERICS, f"numerics must be one of {NUMERICS}, got {self.numerics!r}")
        need(len(self.cameras) >= 1 and len(set(self.cameras)) == len(self.cameras), "cameras must be unique, >= 1")
        need(0 < self.state_dim <= self.pad_dim, f"state_dim must be in 1..{self.pad_dim}")
        need(0 < self.action_dim <= self.pad_dim, f"action_dim must be in 1..{self.pad_dim}")
        c, a = self.context, self.action
        need((c.heads, c.kv_heads, c.head_dim) == (a.heads, a.kv_heads, a.head_dim),
             "context and action experts must share heads, kv_heads and head_dim (joint attention)")
        need(c.depth == a.depth, "context and action experts must have the same depth (joint attention per layer)")
        need(c.heads % c.kv_heads == 0, "heads must be a multiple of kv_heads")
        need(c.head_dim % 2 == 0, "head_dim must be even (RoPE)")
        v = self.vision
        need(v.image_size[0] % v.patch == 0 and v.image_size[1] % v.patch == 0, "image_size must be a multiple of patch")
        need(v.width % v.heads == 0, "vision width must be a multiple of its heads")
        need(v.stem in VISION_STEMS, f"vision stem must be one of {VISION_STEMS}, got {v.stem!r}")
        need("conv" not in v.stem or (v.patch & (v.patch - 1) == 0 and v.patch >= 2),
             f"the conv stem needs a power-of-two patch, got {v.patch}")
        for comp in (self.image_compressor, self.state_compressor, self.action_compressor):
            need(comp.width % comp.heads == 0, "compressor width must be a multiple of its heads")
        side = int(round(self.plain_tokens_per_frame ** 0.5))
        need(side * side == self.plain_tokens_per_frame, "plain_tokens_per_frame must be a square")

    @property
    def image_size(self) -> tuple[int, int]:
        return self.vision.image_size

    @property
    def demo_tokens(self) -> int:
        """Token count of block D (fixed, so caches of different sessions stack): the variant's encoder says."""
        from .registry import DEMO_ENCODERS

        return DEMO_ENCODERS[self.variant].num_tokens(self)

    def replace(self, **changes: Any) -> "ModelConfig":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["robot"] = None if self.robot is None else self.robot.to_dict()  # its own map: a joint layout says its kind
        return d

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "ModelConfig":
        d = {k: v for k, v in drop_retired(d, RETIRED_MODEL_FIELDS, "ModelConfig").items()
             if k not in MOVED_TO_SAMPLING}
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"ModelConfig: unknown keys {unknown}")
        if "numerics" not in d:  # written before the field existed: the model then computed what "legacy" does
            if d.get("tokenizer", "byte") != "byte":
                raise ValueError(f"tokenizer {d['tokenizer']!r} with the pre-pi0 prompt format (BOS + pieces, no "
                                 "cleaning, no trailing newline) is no longer supported: retrain with --tokenizer")
            d["numerics"] = "legacy"
        nested = {"vision": VisionConfig, "context": ExpertConfig, "action": ExpertConfig,
                  "image_compressor": CompressorConfig, "state_compressor": CompressorConfig,
                  "action_compressor": CompressorConfig}
        for key, typ in nested.items():
            if key in d:
                sub = dict(d[key])
                if "image_size" in sub:
                    sub["image_size"] = tuple(sub["image_size"])
                d[key] = typ(**sub)
        for key in ("cameras", "flow_beta"):
            if key in d:
                d[key] = tuple(d[key])
        if "robot" not in d:  # written before layouts were stored, when every checkpoint was LIBERO's
            dims = d.get("state_dim", cls.state_dim), d.get("action_dim", cls.action_dim)
            d["robot"] = legacy_layout(*dims)
            if d["robot"] is None and d.get("action_prior", "none") != "none":
                raise ValueError(f"ModelConfig robot: a config without one loads as LIBERO's layout, for state_dim "
                                 f"8 and action_dim 7 (robots.legacy_layout); this one has {dims[0]} and "
                                 f"{dims[1]}, so its action_prior {d['action_prior']!r} has no layout to align on")
        elif d["robot"] is not None:
            try:
                d["robot"] = layout_from_dict(d["robot"])
            except (ValueError, TypeError) as e:
                raise ValueError(f"ModelConfig robot: {e}") from e
        return cls(**d)


def _paper() -> ModelConfig:
    return ModelConfig(preset="paper")


def _cpu() -> ModelConfig:
    return ModelConfig(
        preset="cpu",
        vocab_size=260,
        vision=VisionConfig(image_size=(64, 64), patch=8, width=128, depth=2, mlp=256, heads=4),
        context=ExpertConfig(128, 4, 512, heads=4, kv_heads=1, head_dim=32),
        action=ExpertConfig(128, 4, 512, heads=4, kv_heads=1, head_dim=32),
        image_compressor=CompressorConfig(4, 128, heads=4),
        state_compressor=CompressorConfig(2, 128, heads=4),
        action_compressor=CompressorConfig(2, 128, heads=4),
    )


def _cpu_conv() -> ModelConfig:
    """`cpu` with the convolutional stem (issue 23: an encoder that localizes); everything else as `cpu`."""
    cfg = _cpu()
    return cfg.replace(preset="cpu_conv", vision=dataclasses.replace(cfg.vision, stem="conv"))


def _tiny() -> ModelConfig:
    return ModelConfig(
        preset="tiny",
        vocab_size=260,
        vision=VisionConfig(image_size=(32, 32), patch=8, width=32, depth=1, mlp=64, heads=2),
        context=ExpertConfig(32, 2, 64, heads=2, kv_heads=1, head_dim=16),
        action=ExpertConfig(32, 2, 64, heads=2, kv_heads=1, head_dim=16),
        image_compressor=CompressorConfig(4, 32, queries=8, heads=2),
        state_compressor=CompressorConfig(2, 32, queries=8, heads=2),
        action_compressor=CompressorConfig(2, 32, queries=8, heads=2),
    )


PRESETS = {"paper": _paper, "cpu": _cpu, "cpu_conv": _cpu_conv, "tiny": _tiny}


def get_config(preset: str, **overrides: Any) -> ModelConfig:
    """A preset by name, with field overrides (e.g. `get_config("tiny", variant="plain", head="l1")`)."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; known: {sorted(PRESETS)}")
    return PRESETS[preset]().replace(**overrides)
