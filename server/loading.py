"""Which model to serve: --ckpt; else a randomly initialized --preset (asked for by name, warned about loudly, and
marked `"weights": "random"` in metadata and /healthz); else the bundled checkpoint (`checkpoints/default`, the
README's default); else a clear error. Also the compute precision (--dtype) and what the checkpoint's actions mean
(its training record, train_config.json), which the metadata publishes."""

from __future__ import annotations

import contextlib
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ContextManager

log = logging.getLogger("contextflow.server")

_HERE = Path(__file__).resolve().parent
BUNDLED_CHECKPOINTS = (_HERE.parent / "checkpoints" / "default", _HERE / "checkpoints" / "default")


class NoModelError(RuntimeError):
    pass


@dataclass
class LoadedPolicy:
    policy: Any  # model ContextFlowPolicy
    weights: str  # "trained" (a checkpoint) | "random" (a --preset without one)
    source: str  # the checkpoint folder, or "preset NAME (random weights)"
    precision: str  # "fp32" | "bf16": what --dtype resolved to on this device
    semantics: dict[str, Any] = field(default_factory=dict)  # what state and actions mean (metadata "semantics")

    def compute(self) -> ContextManager:
        """The context every model call runs in (bf16: autocast; weights stay fp32)."""
        if self.precision == "bf16":
            import torch

            return torch.autocast(self.policy.device.type, dtype=torch.bfloat16)
        return contextlib.nullcontext()


def resolve_device(device: str) -> str:
    import torch

    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise NoModelError(f"--device {device} asked for, but torch sees no CUDA device (use --device cpu)")
    return device


def bundled_checkpoint() -> Path | None:
    return next((p for p in BUNDLED_CHECKPOINTS if p.exists()), None)


def resolve_precision(dtype: str, device: str) -> str:
    import torch

    if dtype == "auto":
        return "bf16" if device.startswith("cuda") and torch.cuda.is_bf16_supported() else "fp32"
    if dtype not in ("fp32", "bf16"):
        raise NoModelError(f"--dtype: expected auto, fp32 or bf16, got {dtype!r}")
    return dtype


def checkpoint_semantics(path: Path) -> dict[str, Any]:
    """What the checkpoint's state and actions mean, from its training record (train_config.json "features" and
    "dataset"); {} when the checkpoint carries none. Normalization is the server's: clients send robot units."""
    record_path = Path(path) / "train_config.json"
    try:
        record = json.loads(record_path.read_text())
    except (OSError, ValueError):
        return {}
    features, dataset = record.get("features") or {}, record.get("dataset") or {}
    out: dict[str, Any] = {
        "state": {"keys": features.get("state"), "names": dataset.get("state_names")},
        "actions": {"keys": features.get("actions"), "names": dataset.get("action_names")},
        "cameras": features.get("cameras"),
        "fps": dataset.get("fps"), "robot_type": dataset.get("robot_type"),
        "normalization": "server-side per-dim z-score with the checkpoint's norm_stats.json: send states and "
                         "receive actions in the training data's units",
    }
    for key in ("action_space", "state_space", "notes"):
        if dataset.get(key) is not None:
            out[key] = dataset[key]
    return out


def load_policy(ckpt: Path | None, preset: str | None, device: str, torch_threads: int | None = None,
                dtype: str = "auto", sampling: dict[str, Any] | None = None) -> LoadedPolicy:
    """The policy to serve, its sampling settings overridden by `sampling` (ServerConfig.sampling_overrides)."""
    loaded = _load(ckpt, preset, device, torch_threads, dtype)
    if sampling:
        policy = loaded.policy
        try:
            policy.set_sampling(policy.sampling.updated(sampling, "contextflow-serve --sampling"))
        except ValueError as exc:
            raise NoModelError(f"{loaded.source}: {exc}") from exc
    return loaded


def _load(ckpt: Path | None, preset: str | None, device: str, torch_threads: int | None,
          dtype: str) -> LoadedPolicy:
    import torch

    from ..model import CheckpointError, build_policy, load_checkpoint

    if torch_threads is not None:
        torch.set_num_threads(torch_threads)  # process-wide: the model worker and the loop thread alike

    device = resolve_device(device)
    precision = resolve_precision(dtype, device)
    path = ckpt or (None if preset is not None else bundled_checkpoint())
    if path is not None:
        try:
            policy = load_checkpoint(path, device=device)
        except CheckpointError as exc:
            raise NoModelError(str(exc)) from exc
        if preset is not None and preset != policy.config.preset:
            log.warning("--preset %s ignored: --ckpt %s holds preset %s", preset, path, policy.config.preset)
        log.info("serving %s (preset %s) on %s, %s", path, policy.config.preset, device, precision)
        return LoadedPolicy(policy, "trained", str(path), precision, checkpoint_semantics(path))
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
    return LoadedPolicy(build_policy(preset, device=device), "random", f"preset {preset} (random weights)", precision)
