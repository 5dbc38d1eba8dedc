"""The one episode loop collection and evaluation share, and the two kinds of agent that drive it.

    record = run_episode(env, episode_index, agent, render_every=1)

renders only at steps where `step % render_every == 0` (0: never), asks the agent for one action per step, and
records what was seen and done (an agent with `label(executed)` chooses the recorded action: ExpertAgent records
the expert's noise-free command). An agent is anything with `reset(env)` and `act(obs) -> action`:
`ExpertAgent` (a scripted expert reading privileged sim state) or `PolicyAgent` (a callable obs -> action chunk,
e.g. a ContextFlowClient's infer, executed `replan_every` actions at a time).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Callable, Protocol

import numpy as np

from ..protocol import Episode
from .base import Expert, SimEnv


class Agent(Protocol):
    def reset(self, env: SimEnv) -> None: ...

    def act(self, obs: dict[str, Any]) -> np.ndarray: ...


class ExpertAgent:
    """A scripted expert; `rng` varies each episode (the caller seeds it per episode for reproducibility)."""

    def __init__(self, expert: Expert, rng: np.random.Generator):
        self.expert, self.rng, self.env = expert, rng, None

    def reset(self, env: SimEnv) -> None:
        self.env = env
        self.expert.reset(env, self.rng)

    def act(self, obs: dict[str, Any]) -> np.ndarray:
        return self.expert.act(self.env)

    def label(self, executed: np.ndarray) -> np.ndarray:
        """What to record for the action just executed: the expert's clean command when it perturbed it."""
        clean = self.expert.label
        return executed if clean is None else np.asarray(clean, dtype=np.float32)


class PolicyAgent:
    """Action chunks from `infer(obs) -> [H, action_dim]`, replanning every `replan_every` actions (a
    contextflow.client.ChunkExecutor does the bookkeeping)."""

    def __init__(self, infer: Callable[[dict[str, Any]], np.ndarray], replan_every: int = 5):
        from ..client import ChunkExecutor

        self.executor = ChunkExecutor(infer, replan_every=replan_every)
        self.replan_every = replan_every

    def reset(self, env: SimEnv) -> None:
        self.executor.reset()

    def act(self, obs: dict[str, Any]) -> np.ndarray:
        return self.executor.step(obs)


@dataclass
class EpisodeRecord:
    prompt: str
    episode_index: int
    success: bool = False
    steps: int = 0
    seconds: float = 0.0
    states: list[np.ndarray] = field(default_factory=list)  # one per step, before the action
    actions: list[np.ndarray] = field(default_factory=list)
    image_steps: list[int] = field(default_factory=list)  # the steps that were rendered
    images: dict[str, list[np.ndarray]] = field(default_factory=dict)  # camera -> frames at image_steps

    def to_episode(self) -> Episode:
        """The episode as a protocol `Episode` (needs a frame at every step: render_every=1)."""
        if len(self.image_steps) != self.steps:
            raise ValueError(f"an Episode needs a frame per step: {len(self.image_steps)} frames, {self.steps} steps")
        return Episode(images={cam: np.stack(frames) for cam, frames in self.images.items()},
                       state=np.stack(self.states), actions=np.stack(self.actions), prompt=self.prompt)


def run_episode(env: SimEnv, episode_index: int, agent: Agent, render_every: int = 1,
                keep_images: bool = True) -> EpisodeRecord:
    """Reset env to episode_index and run agent until env.done(); see the module docstring."""
    start = time.perf_counter()
    env.reset(episode_index)
    agent.reset(env)
    rec = EpisodeRecord(prompt=env.prompt, episode_index=episode_index)
    while not env.done():
        render = render_every > 0 and rec.steps % render_every == 0
        obs = env.observation(render=render)
        action = np.asarray(agent.act(obs), dtype=np.float32)
        if render and keep_images:
            rec.image_steps.append(rec.steps)
            for cam, img in obs["images"].items():
                rec.images.setdefault(cam, []).append(img)
        rec.states.append(np.asarray(obs["state"], dtype=np.float32))
        rec.actions.append(agent.label(action) if hasattr(agent, "label") else action)
        env.step(action)
        rec.steps += 1
    rec.success = bool(env.success())
    rec.seconds = time.perf_counter() - start
    return rec
