"""Every action head and every demo encoder, by the name a config gives it (`ModelConfig.head`, `.variant`).

Config validation, `ModelConfig.demo_tokens`, the CLIs' choices, contextflow-model-info and the pi0 importer all
read these two dicts: a new head or variant is its class (model/heads.py's `ActionHead`, model/demo.py's
`DemoEncoder`) plus one line here (docs/INTERFACES.md, "How to add").
"""

from __future__ import annotations

from .demo import CompressedDemo, DemoEncoder, PlainDemo, TextOnlyDemo
from .heads import ActionHead, DiffusionHead, FlowHead, L1Head

ACTION_HEADS: dict[str, type[ActionHead]] = {
    "flow": FlowHead,
    "l1": L1Head,
    "diffusion": DiffusionHead,
}

DEMO_ENCODERS: dict[str, type[DemoEncoder]] = {
    "contextflow": CompressedDemo,
    "plain": PlainDemo,
    "text_only": TextOnlyDemo,
}


def demo_encoder_parts() -> dict[str, tuple[str, ...]]:
    """Every variant's report rows -> parameter prefixes under `demo_encoder.`, in registry order (a policy has
    one variant's parameters, so the other rows count 0)."""
    out: dict[str, tuple[str, ...]] = {}
    for encoder in DEMO_ENCODERS.values():
        for row, prefixes in encoder.parts.items():
            out[row] = out.get(row, ()) + prefixes
    return out
