"""Training state for exact resume, without pickle: tensors in safetensors, everything else in JSON.

A step folder holds the servable model (model/'s checkpoint format: model.safetensors, config.json,
norm_stats.json, with LoRA merged and EMA weights when EMA is on), split.json, train_config.json and train_state/:
  weights.safetensors    the training module's own state (LoRA adapters unmerged)
  optimizer.safetensors  AdamW moments and steps; optimizer.json its param groups
  ema.safetensors        the EMA shadow (when EMA is on)
  rng_rank<R>.safetensors  each process's torch RNG (the flow-matching noise and time draws)
  state.json             step, world size, the loss history so far
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

STATE_DIR = "train_state"


def _save_tensors(tensors: dict[str, torch.Tensor], path: Path) -> None:
    save_file({k: v.detach().to("cpu").contiguous() for k, v in tensors.items()}, str(path))


def optimizer_state(opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict]:
    sd = opt.state_dict()
    tensors, scalars = {}, {}
    for pid, st in sd["state"].items():
        for k, v in st.items():
            if torch.is_tensor(v):
                tensors[f"{pid}.{k}"] = v
            else:
                scalars[f"{pid}.{k}"] = v
    return tensors, {"param_groups": sd["param_groups"], "scalars": scalars}


def load_optimizer_state(opt: torch.optim.Optimizer, tensors: dict[str, torch.Tensor], meta: dict) -> None:
    state: dict[int, dict] = {}
    for key, v in list(tensors.items()) + list(meta.get("scalars", {}).items()):
        pid, name = key.split(".", 1)
        state.setdefault(int(pid), {})[name] = v
    groups = meta["param_groups"]
    for g in groups:
        if "betas" in g:
            g["betas"] = tuple(g["betas"])
    opt.load_state_dict({"state": state, "param_groups": groups})


def rng_state() -> dict[str, torch.Tensor]:
    out = {"cpu": torch.get_rng_state()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        out["cuda"] = torch.cuda.get_rng_state()
    return out


def set_rng_state(tensors: dict[str, torch.Tensor]) -> None:
    torch.set_rng_state(tensors["cpu"])
    if "cuda" in tensors and torch.cuda.is_available():
        torch.cuda.set_rng_state(tensors["cuda"])


def save_train_state(folder: Path, module: torch.nn.Module, opt: torch.optim.Optimizer, ema, info: dict,
                     rank: int, world: int, rng_by_rank: list[dict[str, torch.Tensor]]) -> None:
    """Rank 0 writes everything; `rng_by_rank` holds every rank's RNG (gathered by the trainer)."""
    d = Path(folder) / STATE_DIR
    d.mkdir(parents=True, exist_ok=True)
    _save_tensors(module.state_dict(), d / "weights.safetensors")
    tensors, meta = optimizer_state(opt)
    _save_tensors(tensors, d / "optimizer.safetensors")
    (d / "optimizer.json").write_text(json.dumps(meta))
    if ema is not None:
        _save_tensors(ema.state_dict(), d / "ema.safetensors")
    for r, st in enumerate(rng_by_rank):
        _save_tensors(st, d / f"rng_rank{r}.safetensors")
    (d / "state.json").write_text(json.dumps({**info, "world_size": world}, indent=1))


def read_state_info(folder: Path) -> dict:
    path = Path(folder) / STATE_DIR / "state.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: missing (not a training checkpoint: nothing to resume)")
    return json.loads(path.read_text())


def load_train_state(folder: Path, module: torch.nn.Module, opt: torch.optim.Optimizer, ema, rank: int,
                     world: int) -> tuple[dict, bool]:
    """-> (state.json, whether this rank's RNG was restored: not when the world size changed)."""
    d = Path(folder) / STATE_DIR
    info = read_state_info(folder)
    for name in ("weights.safetensors", "optimizer.safetensors", "optimizer.json"):
        if not (d / name).is_file():
            raise FileNotFoundError(f"{d / name}: missing (incomplete training checkpoint)")
    module.load_state_dict(load_file(str(d / "weights.safetensors")), strict=True)
    load_optimizer_state(opt, load_file(str(d / "optimizer.safetensors")),
                         json.loads((d / "optimizer.json").read_text()))
    if ema is not None:
        if not (d / "ema.safetensors").is_file():
            raise FileNotFoundError(f"{d / 'ema.safetensors'}: missing (the checkpoint was trained without EMA)")
        ema.load_state_dict(load_file(str(d / "ema.safetensors")))
    rng_path = d / f"rng_rank{rank}.safetensors"
    if info.get("world_size") == world and rng_path.is_file():
        set_rng_state(load_file(str(rng_path)))
        return info, True
    return info, False


def latest_step_folder(out: Path) -> Path | None:
    p = Path(out) / "latest.json"
    if not p.is_file():
        return None
    rel = json.loads(p.read_text()).get("path")
    return (Path(out) / rel) if rel else None


def write_latest(out: Path, step_folder: Path, step: int) -> None:
    tmp = Path(out) / ".latest.json.tmp"
    tmp.write_text(json.dumps({"step": step, "path": os.path.relpath(step_folder, out)}))
    os.replace(tmp, Path(out) / "latest.json")
