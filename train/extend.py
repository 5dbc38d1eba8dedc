"""`--init`: a trained ContextFlow checkpoint as a run's starting point, extended by the run's model overrides.

The overrides that extend a trained model (`extensions`): the action prior, a conv stem beside a patch map; and the ablations' demo encoders (text_only, plain), which replace the trained one (the
ablations from the same weights). New layers join the trained weights at their initialization
(model/checkpoint.py `extend_policy`); other overrides of a trained model's shape are not applied to it.
"""

from __future__ import annotations

from dataclasses import replace

from ..model import ContextFlowPolicy, load_checkpoint
from ..model.checkpoint import extend_policy
from ..model.config import ModelConfig

ABLATION_VARIANTS = ("text_only", "plain")  # demo encoders an --init checkpoint may be switched to
DEMO_ENCODER_DROPS = ("demo_encoder.",)  # the weights such a switch leaves behind (plain's start at their init)


def extensions(config: ModelConfig, overrides: dict) -> dict:
    """The changes (`extend_policy` keywords) by which model `overrides` extend a checkpoint of `config`."""
    changes: dict = {}
    if overrides.get("variant") in ABLATION_VARIANTS and overrides["variant"] != config.variant:
        changes["variant"] = overrides["variant"]
    if overrides.get("action_prior", config.action_prior) != config.action_prior:  # what the head is relative to
        changes["action_prior"] = overrides["action_prior"]
    stem = overrides.get("vision_stem")
    if stem is not None and stem != config.vision.stem:
        if (config.vision.stem, stem) != ("patch", "patch_conv"):
            raise ValueError(f"--vision-stem {stem}: --init's checkpoint has the {config.vision.stem!r} stem; a "
                             f"trained stem can only be extended, 'patch' to 'patch_conv'")
        changes["vision"] = replace(config.vision, stem=stem)
    return changes


def policy_from_init(path: str, cameras: tuple[str, ...], state_dim: int, action_dim: int,
                     overrides: dict) -> ContextFlowPolicy:
    """The checkpoint at `path` on the CPU, checked against the dataset's cameras and dims, extended by
    `overrides`. Raises ValueError naming what does not match."""
    policy = load_checkpoint(path, device="cpu")
    cfg = policy.config
    if tuple(cfg.cameras) != tuple(cameras) or (cfg.state_dim, cfg.action_dim) != (state_dim, action_dim):
        raise ValueError(f"--init {path}: cameras {cfg.cameras}, dims ({cfg.state_dim}, {cfg.action_dim})"
                         f" do not match the dataset's {cameras}, ({state_dim}, {action_dim})")
    changes = extensions(cfg, overrides)
    if not changes:
        return policy
    drop = DEMO_ENCODER_DROPS if "variant" in changes else ()
    return extend_policy(policy, drop=drop, **changes)
