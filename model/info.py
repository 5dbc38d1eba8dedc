"""`contextflow-model-info --preset paper`: parameter counts per part (built on the meta device: no memory)."""

from __future__ import annotations

import argparse

import torch

from .config import PRESETS, ModelConfig, get_config
from .policy import ContextFlowPolicy
from .registry import DEMO_ENCODERS, demo_encoder_parts


def _count(module: torch.nn.Module, prefixes: tuple[str, ...] = ("",)) -> int:
    return sum(p.numel() for n, p in module.named_parameters() if n.startswith(prefixes))


def param_counts(config: ModelConfig) -> dict[str, int]:
    """Parameters per part of the model, plus "total"."""
    with torch.device("meta"):
        policy = ContextFlowPolicy(config)
    parts = {
        "vision encoder": _count(policy.vision),
        "text embedding": _count(policy.text_embed),
        **{row: _count(policy.demo_encoder, prefixes) for row, prefixes in demo_encoder_parts().items()},
        "context expert": _count(policy.transformer.experts[0]),
        "action expert": _count(policy.transformer.experts[1]),
        "action head (state/action/time)": _count(policy.head),
    }
    parts["total"] = _count(policy)
    return parts


def build_parser() -> argparse.ArgumentParser:
    # model/ imports torch only, so not the shared protocol.cli_help formatter; its defaults are all meaningful
    ap = argparse.ArgumentParser(prog="contextflow-model-info", description=__doc__,
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--preset", default="paper", choices=sorted(PRESETS), help="model preset")
    ap.add_argument("--variant", default=None, choices=list(DEMO_ENCODERS), help="demo encoder (unset: the preset's)")
    ap.add_argument("--vocab-size", type=int, default=None, help="override (paper: PaliGemma's 257,152)")
    return ap


def main(argv: list[str] | None = None) -> None:
    ap = build_parser()
    args = ap.parse_args(argv)
    overrides = {k: v for k, v in (("variant", args.variant), ("vocab_size", args.vocab_size)) if v is not None}
    config = get_config(args.preset, **overrides)
    counts = param_counts(config)
    print(f"preset {config.preset} (variant {config.variant}, head {config.head}, vocab {config.vocab_size:,})")
    for name, n in counts.items():
        print(f"  {name:34s} {n:>15,d}  ({n / 1e6:9.2f} M)")


if __name__ == "__main__":
    main()
