"""contextflow.model: the ContextFlow policy in PyTorch, with a per-session demo cache (see docs/INTERFACES.md)."""

from .cache import DemoCache, KVCache
from .checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from .config import PRESETS, CompressorConfig, ExpertConfig, ModelConfig, VisionConfig, get_config
from .normalize import NormStats
from .policy import ContextFlowPolicy, build_policy

__all__ = [
    "CheckpointError", "CompressorConfig", "ContextFlowPolicy", "DemoCache", "ExpertConfig", "KVCache",
    "ModelConfig", "NormStats", "PRESETS", "VisionConfig", "build_policy", "get_config", "load_checkpoint",
    "save_checkpoint",
]
