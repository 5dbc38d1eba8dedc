"""Stand-ins for a pi0 checkpoint and PaliGemma's tokenizer, built offline at any size.

HF `transformers` builds SiglipVisionModel and GemmaModel from config objects with random weights; their state
dicts, renamed to pi0's key tree (openpi's PaliGemmaWithExpertModel, ../shared/REFERENCE.md), are written as
model.safetensors + config.json in openpi's layout or LeRobot's (`model.` prefix, `time_mlp_*`). The shapes come from
a ContextFlow ModelConfig, so a `tiny`-sized "pi0-shaped" checkpoint stays small.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import torch
from safetensors.torch import save_file

from contextflow.model import ModelConfig

P = "paligemma_with_expert.paligemma.model."
V = P + "vision_tower.vision_model."
E = "paligemma_with_expert.gemma_expert.model."
LM = P + "language_model."

PROMPTS = ["pick up the black bowl and place it on the plate", "put the bowl on the stove",
           "pick up the milk and place it in the basket", "open the top drawer of the cabinet",
           "turn on the stove and put the moka pot on it", "put both the alphabet soup and the tomato sauce in the "
           "basket", "stack the red cube on the green cube", "push_the_button\nthen wait"]


def hf_siglip(cfg: ModelConfig, seed: int = 0):
    from transformers import SiglipVisionConfig, SiglipVisionModel

    v = cfg.vision
    hf = SiglipVisionModel(SiglipVisionConfig(
        hidden_size=v.width, intermediate_size=v.mlp, num_hidden_layers=v.depth, num_attention_heads=v.heads,
        num_channels=3, image_size=v.image_size[0], patch_size=v.patch, hidden_act="gelu_pytorch_tanh",
        layer_norm_eps=1e-6, vision_use_head=False))
    return _randomize(hf, seed)


def hf_gemma(width: int, depth: int, mlp: int, heads: int, kv_heads: int, head_dim: int, vocab: int = 64,
             seed: int = 0):
    from transformers import GemmaConfig, GemmaModel

    hf = GemmaModel(GemmaConfig(
        hidden_size=width, intermediate_size=mlp, num_hidden_layers=depth, num_attention_heads=heads,
        num_key_value_heads=kv_heads, head_dim=head_dim, vocab_size=vocab, hidden_act="gelu_pytorch_tanh",
        rms_norm_eps=1e-6, max_position_embeddings=4096))
    return _randomize(hf, seed)


def _randomize(model: torch.nn.Module, seed: int) -> torch.nn.Module:
    """Every parameter random and away from its init (norm weights too: a (1 + w) vs w mix-up must show)."""
    g = torch.Generator().manual_seed(seed)
    layer_norm_weights = {id(m.weight) for m in model.modules() if isinstance(m, torch.nn.LayerNorm)}
    with torch.no_grad():
        for p in model.parameters():
            if p.ndim >= 2:  # matrices, conv kernels, tables: unit-scale outputs
                p.copy_(torch.randn(p.shape, generator=g) * p[0].numel() ** -0.5)
            else:  # biases, Gemma's (1 + w) norm weights around 0, LayerNorm weights around 1
                p.copy_(torch.randn(p.shape, generator=g) * 0.2 + (1.0 if id(p) in layer_norm_weights else 0.0))
    return model.eval().float()


@dataclass
class Pi0Stand:
    """The HF modules a synthetic pi0 checkpoint was written from, and its tensors (canonical openpi keys)."""

    siglip: torch.nn.Module
    expert: torch.nn.Module
    tensors: dict[str, torch.Tensor]


def pi0_tensors(cfg: ModelConfig, seed: int = 0, vocab: int = 64, with_language_model: bool = True) -> Pi0Stand:
    """pi0's key tree at `cfg`'s sizes: SigLIP, projector, Gemma action expert, heads (+ a 1-layer language model
    whose embed_tokens [vocab, context width] can seed the text embedding)."""
    siglip = hf_siglip(cfg, seed)
    a = cfg.action
    expert = hf_gemma(a.width, a.depth, a.mlp, a.heads, a.kv_heads, a.head_dim, seed=seed + 1)
    out = {}
    for k, v in siglip.state_dict().items():  # "vision_model.X" (transformers 4) or "X" (5)
        out[V + k.removeprefix("vision_model.")] = v
    for k, v in expert.state_dict().items():
        if not k.startswith("embed_tokens."):  # openpi drops the expert's token embedding
            out[E + k] = v
    g = torch.Generator().manual_seed(seed + 2)
    c1, w, p = cfg.context.width, a.width, cfg.pad_dim

    def lin(name: str, o: int, i: int) -> None:
        out[name + ".weight"] = torch.randn(o, i, generator=g) * i ** -0.5
        out[name + ".bias"] = torch.randn(o, generator=g) * 0.1

    lin(P + "multi_modal_projector.linear", c1, cfg.vision.width)
    lin("state_proj", w, p)
    lin("action_in_proj", w, p)
    lin("action_time_mlp_in", w, 2 * w)
    lin("action_time_mlp_out", w, w)
    lin("action_out_proj", p, w)
    if with_language_model:
        lm = hf_gemma(c1, 1, 2 * c1, cfg.context.heads, cfg.context.kv_heads, cfg.context.head_dim, vocab=vocab,
                      seed=seed + 3)
        for k, v in lm.state_dict().items():
            out[LM + k] = v
    return Pi0Stand(siglip, expert, {k: v.contiguous() for k, v in out.items()})


def write_pi0(folder: Path, tensors: dict[str, torch.Tensor], layout: str = "openpi",
              dtype: torch.dtype = torch.float32) -> Path:
    """model.safetensors + config.json in openpi's layout or LeRobot's."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    if layout == "lerobot":
        renamed = {}
        for k, v in tensors.items():
            k = k.replace("action_time_mlp_", "time_mlp_") if k.startswith("action_time_mlp_") else k
            renamed["model." + k] = v
        tensors = renamed
        config = {"type": "pi0", "chunk_size": 50, "max_action_dim": 32, "max_state_dim": 32,
                  "paligemma_variant": "gemma_2b", "action_expert_variant": "gemma_300m"}
    else:
        config = {"action_dim": 32, "action_horizon": 50, "paligemma_variant": "gemma_2b",
                  "action_expert_variant": "gemma_300m", "precision": "bfloat16" if dtype == torch.bfloat16
                  else "float32"}
    save_file({k: v.to(dtype).contiguous() for k, v in tensors.items()}, str(folder / "model.safetensors"))
    (folder / "config.json").write_text(json.dumps(config))
    return folder


def train_sentencepiece(path: Path, vocab_size: int = 400) -> Path:
    """A small SentencePiece model shaped like PaliGemma's: pad 0, eos 1, bos 2, unk 3, identity normalization,
    "\\n" as its own piece, byte fallback. -> the .model file."""
    import sentencepiece as spm

    corpus = [p.replace("_", " ").replace("\n", " ") for p in PROMPTS] * 20
    prefix = Path(path).with_suffix("")
    spm.SentencePieceTrainer.train(
        sentence_iterator=iter(corpus), model_prefix=str(prefix), vocab_size=vocab_size, model_type="unigram",
        pad_id=0, eos_id=1, bos_id=2, unk_id=3, normalization_rule_name="identity", add_dummy_prefix=False,
        remove_extra_whitespaces=False, user_defined_symbols=["\n"], byte_fallback=True, hard_vocab_limit=False,
        minloglevel=2, num_threads=1)
    return prefix.with_suffix(".model")
