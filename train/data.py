"""What a run trains on: the dataset and its task split, the validation episodes held out of it, the model config
the dataset fixes (the recipe's preset at the dataset's cameras and dims, or an `--init` checkpoint checked against
them), normalization stats over the training episodes, and the in-context samplers."""

from __future__ import annotations

import os
from dataclasses import dataclass, replace

from ..datasets import EpisodeReader, EpisodeStore, open_dataset
from ..model import ContextFlowPolicy, get_config
from ..model.config import ModelConfig
from ..robots import Layout, robot_of_dataset
from ..model.normalize import NormStats
from ..protocol import DemoSpec
from .extend import policy_from_init
from .recipes import TrainConfig
from .sampler import InContextSampler
from .split import TaskSplit, load_split
from .stats import compute_norm_stats


def select_episodes(reader: EpisodeReader, split: TaskSplit) -> list[int]:
    return [e.index for e in reader.episodes if split.is_seen(e.task)]


def hold_out_validation(reader: EpisodeReader, episodes: list[int], per_task: int) -> tuple[list[int], list[int]]:
    """-> (train, validation): each task's last `per_task` episodes validate, when it keeps two to train on (a
    training frame's demo comes from another episode of its task)."""
    by_task: dict[str, list[int]] = {}
    for i in episodes:
        by_task.setdefault(reader.episodes[i].task, []).append(i)
    val = {i for eps in by_task.values() if per_task and len(eps) - per_task >= 2 for i in eps[-per_task:]}
    return [i for i in episodes if i not in val], [i for i in episodes if i in val]


def dataset_record(reader: EpisodeReader) -> dict:
    """What the training data's vectors mean, as the checkpoint records it (train_config.json "dataset") and
    contextflow-serve publishes it (metadata "semantics"): per-dim names where the dataset gives them, its fps label
    and robot type."""
    f = reader.features
    return {"fps": reader.fps, "robot_type": reader.robot_type, "state_names": reader.vector_names(f.state),
            "action_names": reader.vector_names(f.actions)}


def dataset_layout(reader: EpisodeReader, state_dim: int, action_dim: int) -> Layout | None:
    """The layout of the robot the training data names (info.json `robot_type`, robots/), which the checkpoint stores
    as ModelConfig.robot; None where the data names no robot this project describes. Data whose dims are not its
    robot's is refused (ValueError naming robot_type, the robot and its dims)."""
    robot = robot_of_dataset(reader.robot_type, state_dim, action_dim)
    return None if robot is None else robot.layout


@dataclass
class TrainingData:
    reader: EpisodeReader
    split: TaskSplit
    train_episodes: list[int]
    val_episodes: list[int]
    model_config: ModelConfig
    init_policy: ContextFlowPolicy | None  # --init's weights (extended), which the trainer starts from
    store: EpisodeStore
    stats: NormStats
    sampler: InContextSampler
    val_sampler: InContextSampler | None  # None without validation episodes


def load_training_data(data: str | os.PathLike | list, split: str, features: str, config: TrainConfig,
                       model_overrides: dict, init: str | None) -> TrainingData:
    """Raises ValueError (DatasetError) for a split that leaves nothing to train on or an --init that does not fit."""
    reader = open_dataset(data, features)
    task_split = load_split(split)
    task_split.check(reader.tasks)  # on every rank: a rank that raised alone would leave the rest waiting
    train_episodes, val_episodes = hold_out_validation(reader, select_episodes(reader, task_split),
                                                       config.val_episodes)
    if not train_episodes:
        raise ValueError(f"split {split!r} holds out every task of {data}: nothing to train on "
                         f"(tasks: {reader.tasks[:5]}...)")
    state, actions = reader.low_dim(train_episodes[0])
    init_policy = None
    if init:
        init_policy = policy_from_init(init, reader.cameras, int(state.shape[1]), int(actions.shape[1]),
                                       model_overrides)
        mcfg = init_policy.config
    else:
        fields = {k: v for k, v in model_overrides.items() if k != "vision_stem"}
        dims = int(state.shape[1]), int(actions.shape[1])
        mcfg = get_config(config.model, cameras=reader.cameras, state_dim=dims[0], action_dim=dims[1],
                          robot=dataset_layout(reader, *dims), **fields)
        if "vision_stem" in model_overrides:
            mcfg = mcfg.replace(vision=replace(mcfg.vision, stem=model_overrides["vision_stem"]))
    store = EpisodeStore(reader, mcfg.image_size, int(config.cache_gb * (1 << 30)))
    stats = compute_norm_stats(store, train_episodes)
    labels = any(config.aux_weights.values())  # the training-only heads read simulator labels (train/aux.py)
    spec = DemoSpec(mcfg.demo_frames, mcfg.demo_states, mcfg.demo_actions)
    sampler = InContextSampler(store, train_episodes, mcfg.action_horizon, spec, seed=config.seed,
                               samples_per_demo=config.samples_per_demo, prompt_dropout=config.prompt_dropout,
                               hold_last=config.hold_last, shift=config.shift, labels=labels)
    val_sampler = InContextSampler(store, val_episodes, mcfg.action_horizon, spec, seed=config.seed + 1,
                                   samples_per_demo=config.samples_per_demo, demo_episodes=train_episodes,
                                   labels=labels) if val_episodes else None
    return TrainingData(reader, task_split, train_episodes, val_episodes, mcfg, init_policy, store, stats, sampler,
                        val_sampler)
