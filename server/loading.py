"""Which model to serve: --ckpt; else a randomly initialized --preset (asked for by name, warned about loudly); else
the bundled checkpoint (`checkpoints/default`, the README's default); else a clear error."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

log = logging.getLogger("contextflow.server")

_HERE = Path(__file__).resolve().parent
BUNDLED_CHECKPOINTS = (_HERE.parent / "checkpoints" / "default", _HERE / "checkpoints" / "default")


class NoModelError(RuntimeError):
    pass


def resolve_device(device: str) -> str:
    import torch

    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise NoModelError(f"--device {device} asked for, but torch sees no CUDA device (use --device cpu)")
    return device


def bundled_checkpoint() -> Path | None:
    return next((p for p in BUNDLED_CHECKPOINTS if p.exists()), None)


def load_policy(ckpt: Path | None, preset: str | None, device: str, torch_threads: int | None = None) -> Any:
    import torch

    from ..model import CheckpointError, build_policy, load_checkpoint

    if torch_threads is not None:
        torch.set_num_threads(torch_threads)  # process-wide: the model worker thread uses it too

    device = resolve_device(device)
    path = ckpt or (None if preset is not None else bundled_checkpoint())
    if path is not None:
        try:
            policy = load_checkpoint(path, device=device)
        except CheckpointError as exc:
            raise NoModelError(str(exc)) from exc
        if preset is not None and preset != policy.config.preset:
            log.warning("--preset %s ignored: --ckpt %s holds preset %s", preset, path, policy.config.preset)
        log.info("serving %s (preset %s) on %s", path, policy.config.preset, device)
        return policy
    if preset is None:
        raise NoModelError(
            "no checkpoint to serve: pass --ckpt PATH (a saved ContextFlow checkpoint), or --preset NAME to serve "
            f"a randomly initialized model (no bundled checkpoint in {', '.join(map(str, BUNDLED_CHECKPOINTS))})"
        )
    banner = "!" * 78
    log.warning(
        "\n%s\n!! NO CHECKPOINT: serving preset %r with RANDOM WEIGHTS. Its actions are meaningless;\n"
        "!! use this for smoke tests and benchmarks only. Pass --ckpt PATH to serve a trained model.\n%s",
        banner, preset, banner,
    )
    return build_policy(preset, device=device)
