"""contextflow-train: a LeRobot / LIBERO dataset -> a checkpoint folder `contextflow-serve --ckpt` loads.

    contextflow-train --data PATH --recipe cpu --out CKPT [--split none|paper|FILE] [--steps N] [--resume] ...
    torchrun --nproc-per-node 2 -m contextflow.train --data PATH --recipe cpu --out CKPT
    torchrun --nproc-per-node 8 -m contextflow.train --data PATH --recipe paper --out CKPT \
        --init-pi0 PI0_FOLDER --tokenizer paligemma_tokenizer.model --fsdp      # the paper's recipe, from pi0

--recipe names a training recipe (train/recipes.py: paper, cpu, cpu_conv, tiny), which names its model preset
(--preset, its old name, still works). Any flag given overrides the recipe. --resume continues the run in --out
from its latest checkpoint (same recipe, split and model unless flags say otherwise; extend a run with a larger
--steps).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from ..protocol.cli_help import HelpFormatter
from .recipes import RECIPES, TrainConfig, get_recipe

# flag -> TrainConfig field, for the flags that override the recipe
_OVERRIDES = {
    "steps": "steps", "batch_size": "batch_size", "grad_accum": "grad_accum", "lr": "lr", "min_lr": "min_lr",
    "warmup_steps": "warmup_steps", "weight_decay": "weight_decay", "grad_clip": "grad_clip",
    "lora_rank": "lora_rank", "lora_alpha": "lora_alpha", "ema": "ema_decay", "samples_per_demo": "samples_per_demo",
    "prompt_dropout": "prompt_dropout", "hold_last": "hold_last", "shift": "shift",
    "val_episodes": "val_episodes",
    "val_every": "val_every", "val_samples": "val_samples",
    "aux_pos": "aux_pos", "aux_role": "aux_role", "aux_objectness": "aux_objectness",
    "precision": "precision", "fsdp": "fsdp", "save_every": "save_every", "keep": "keep_checkpoints",
    "log_every": "log_every",
    "seed": "seed", "workers": "workers", "cache_gb": "cache_gb",
}


def build_parser() -> argparse.ArgumentParser:
    from ..model.config import ATTENTION_MODES, VISION_STEMS, canonical_attention  # (torch: not at import)
    from ..model.prior import ACTION_PRIORS
    from ..model.registry import ACTION_HEADS, DEMO_ENCODERS

    p = argparse.ArgumentParser(prog="contextflow-train", description=__doc__.split("\n\n")[0],
                                formatter_class=HelpFormatter)
    p.add_argument("--data", required=True, nargs="+",
                   help="LeRobot dataset folder (v2.x / v3.0) or LIBERO .hdf5 file/folder; several are read as one")
    p.add_argument("--out", required=True, help="checkpoint folder to write (servable: model.safetensors, ...)")
    p.add_argument("--recipe", "--preset", dest="recipe", choices=sorted(RECIPES), default=None,
                   help="training recipe, which names its model preset (unset: cpu; --preset is its old name)")
    p.add_argument("--split", default=None, help="tasks held out of training: none (unset: train on every task), "
                                                  "paper (the paper's eight held-out LIBERO tasks), or a JSON/text "
                                                  "task file")
    p.add_argument("--features", default=None, help="auto, libero, lerobot, libero_hdf5, libero_hdf5_joints or a "
                                                     "JSON feature map (unset: auto)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its latest checkpoint")
    p.add_argument("--init", default=None, help="start from this checkpoint's weights (not its optimizer)")
    p.add_argument("--init-pi0", default=None, metavar="PATH",
                   help="start SigLIP, the action expert and pi0's state/action/time projections from a pi0 PyTorch "
                        "checkpoint (openpi's converted folder or LeRobot's pi0 / pi0_base: model.safetensors + "
                        "config.json); the context expert and compressors stay random (paper Sec. 4)")
    p.add_argument("--stop-at", type=int, default=None, help="stop after this step (the schedule still spans --steps)")
    p.add_argument("--device", default="auto", help="auto, cpu, cuda")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads per process (unset: torch's)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--tensorboard", action="store_true", help="also write the loss rows as TensorBoard event files "
                                                              "in OUT/tensorboard")
    g = p.add_argument_group("recipe overrides (unset: the recipe's value, shown as cpu / paper / tiny)")
    g.add_argument("--steps", type=int, help="optimizer steps (the schedule's length)")
    g.add_argument("--batch-size", type=int, help="samples per process per micro-step")
    g.add_argument("--grad-accum", type=int, help="micro-steps per optimizer step")
    g.add_argument("--lr", type=float, help="peak learning rate")
    g.add_argument("--min-lr", type=float, help="cosine floor")
    g.add_argument("--warmup-steps", type=int, help="linear warm-up steps")
    g.add_argument("--weight-decay", type=float, help="AdamW weight decay")
    g.add_argument("--grad-clip", type=float, help="max gradient norm (0: off)")
    g.add_argument("--lora-rank", type=int, help="LoRA rank on the action expert (0: train it in full)")
    g.add_argument("--lora-alpha", type=float, help="LoRA scale alpha")
    g.add_argument("--ema", type=float, help="EMA decay (0: off)")
    g.add_argument("--samples-per-demo", type=int, help="samples drawn per demo (the demo is encoded once for them)")
    g.add_argument("--prompt-dropout", type=float, help="fraction of demo groups trained without the prompt")
    g.add_argument("--shift", type=int, metavar="PX", help="image augmentation: observations and each demo shifted by "
                   "up to +-PX pixels (edge-padded random crop); 0: off")
    g.add_argument("--aux-pos", type=float, metavar="W", help="loss weight of the training-only head that predicts "
                   "where the demo's object is now and where it goes, relative to the hand (train/aux.py; needs "
                   "datasets collected with --labels); 0: off")
    g.add_argument("--aux-role", type=float, metavar="W", help="loss weight of the per-patch role head (the demo's "
                   "target, its destination, other objects, robot, background) on the demo-aware image tokens")
    g.add_argument("--aux-objectness", type=float, metavar="W", help="loss weight of the per-patch objectness head "
                   "(background, robot, object) on the vision tokens")
    g.add_argument("--hold-last", action="store_true", default=None,
                   help="supervise chunk rows past an episode's end with the held last action (unset: masked)")
    g.add_argument("--precision", choices=("auto", "fp32", "bf16"),
                   help="auto: bf16 autocast on CUDA, fp32 on CPU")
    g.add_argument("--fsdp", action="store_true", default=None,
                   help="shard parameters, gradients and AdamW state over the torchrun processes (FSDP, "
                        "fully_shard) instead of replicating them (DDP); bf16 compute, fp32 gradient reduction")
    g.add_argument("--save-every", type=int, help="steps between step checkpoints")
    g.add_argument("--val-episodes", type=int, help="per seen task, its last N episodes are held out of training "
                                                    "for a validation loss in loss.csv (0: none)")
    g.add_argument("--val-every", type=int, help="steps between validation losses (0: at every checkpoint)")
    g.add_argument("--val-samples", type=int, help="fixed validation samples per measurement")
    g.add_argument("--keep", type=int, help="step checkpoints to keep (0: all)")
    g.add_argument("--log-every", type=int, help="steps per loss.csv row")
    g.add_argument("--seed", type=int, help="sampling and initialization seed")
    g.add_argument("--workers", type=int, help="data loader processes")
    g.add_argument("--cache-gb", type=float, help="decoded episodes kept in memory per process")
    for action in g._group_actions:  # each override's help ends with the recipes' values
        name = _OVERRIDES[action.dest]
        values = " / ".join(str(getattr(RECIPES[r], name)) for r in ("cpu", "paper", "tiny"))
        action.help = f"{action.help + ' ' if action.help else ''}[{values}]"
    m = p.add_argument_group("model overrides (new runs; unset: the model preset's)")
    m.add_argument("--attention", choices=ATTENTION_MODES, type=canonical_attention,
                   help="block_causal (demo KV cached) or demo_obs_joint (demo and observation one bidirectional "
                        "block; its old name `paper` is accepted)")
    m.add_argument("--head", choices=list(ACTION_HEADS), help="action head (model/registry.py)")
    m.add_argument("--variant", choices=list(DEMO_ENCODERS),
                   help="demo encoder (model/registry.py); plain: no compressors; text_only: no demo")
    m.add_argument("--action-horizon", type=int, help="actions per chunk")
    m.add_argument("--action-prior", choices=ACTION_PRIORS,
                   help="demo_path: the head models the chunk minus the demo's own actions from the demo step nearest "
                        "the robot's state (model/prior.py), so copying the demo is the untrained default; demo_track: "
                        "plus a correction back onto the demo's path (hand-delta actions; joint targets need none); both "
                        "need data of a robot described in robots/ (LIBERO's Panda, ALOHA)")
    m.add_argument("--demo-states", type=int, help="demo state rows the model reads (a longer demo is subsampled to it)")
    m.add_argument("--demo-actions", type=int,
                   help="demo action rows the model reads: with an action prior the chunk replays them, so an episode "
                        "subsampled to fewer rows is replayed faster (ALOHA's 50 Hz demos: 400 keeps every step)")
    m.add_argument("--vision-stem", choices=VISION_STEMS,
                   help="how image tokens are made (model/vision.py); with --init, a 'patch' checkpoint is extended "
                        "to 'patch_conv' (a conv stem beside its patch map, answers unchanged until it trains)")
    m.add_argument("--tokenizer", metavar="PATH.model",
                   help="SentencePiece model for prompts (PaliGemma's paligemma_tokenizer.model with --init-pi0), "
                        "in pi0's prompt format; copied into the checkpoint (unset: byte-level)")
    return p


def resolve_run(args: argparse.Namespace) -> tuple[TrainConfig, str, str, dict]:
    """-> (train config, split, features, model overrides), from the saved run when resuming."""
    from ..model.config import canonical_attention

    overrides = {field: getattr(args, flag) for flag, field in _OVERRIDES.items() if getattr(args, flag) is not None}
    model_overrides = {k: getattr(args, k) for k in ("attention", "head", "variant", "action_horizon", "tokenizer",
                                                     "action_prior", "vision_stem", "demo_states", "demo_actions")
                       if getattr(args, k) is not None}
    out = Path(args.out)
    if args.resume:
        saved_path = out / "train_config.json"
        if not saved_path.is_file():
            raise SystemExit(f"contextflow-train: --resume: {saved_path} missing (no run to resume in {out})")
        saved = json.loads(saved_path.read_text())
        cfg = TrainConfig.from_dict(saved["train"])
        if args.recipe is not None and args.recipe != cfg.recipe:
            raise SystemExit(f"contextflow-train: --resume: the run in {out} uses recipe {cfg.recipe!r}, "
                             f"not {args.recipe!r}")
        saved_overrides = dict(saved.get("model_overrides", {}))
        if "attention" in saved_overrides:  # a run started before the rename may say "paper"
            saved_overrides["attention"] = canonical_attention(saved_overrides["attention"])
        if model_overrides and model_overrides != saved_overrides:
            raise SystemExit("contextflow-train: --resume: model overrides cannot change on resume")
        split = args.split or str(out / "split.json")
        features = args.features or saved.get("features", "auto")
        args.init = args.init or saved.get("init")  # the model config came from it
        args.init_pi0 = args.init_pi0 or saved.get("init_pi0")
        model_overrides = saved_overrides
        config_path = out / "config.json"  # a run started before ModelConfig.numerics existed keeps its numerics
        if "numerics" not in model_overrides and config_path.is_file() and \
                "numerics" not in json.loads(config_path.read_text()):
            model_overrides["numerics"] = "legacy"
        return cfg.replace(**overrides), split, features, model_overrides
    cfg = get_recipe(args.recipe or "cpu", **overrides)
    return cfg, args.split or "none", args.features or "auto", model_overrides


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    import torch

    if args.threads:
        torch.set_num_threads(args.threads)
    from ..datasets import DatasetError
    from .trainer import Trainer

    cfg, split, features, model_overrides = resolve_run(args)
    try:
        trainer = Trainer(args.data, args.out, cfg, split=split, features=features, device=args.device,
                          init=args.init, model_overrides=model_overrides, progress=not args.no_progress,
                          tensorboard=args.tensorboard, init_pi0=args.init_pi0)
    except (DatasetError, ValueError, FileNotFoundError) as exc:
        print(f"contextflow-train: {exc}", file=sys.stderr)
        return 2
    try:
        if args.resume:
            step = trainer.resume()
            logging.getLogger("contextflow.train").info("resuming %s at step %d of %d", args.out, step, cfg.steps)
        result = trainer.train(stop_at=args.stop_at)
        if trainer.dist.main:
            last = result.history[-1]["loss"] if result.history else float("nan")
            print(f"contextflow-train: step {result.step}/{cfg.steps}, loss {last:.4f}, checkpoint {args.out}")
    finally:
        trainer.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
