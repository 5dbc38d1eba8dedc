"""The one episode loop collection and evaluation share, and the two kinds of agent that drive it.

    record = run_episode(env, episode_index, agent, render_every=1)

renders only at steps where `step % render_every == 0` (0: never; an agent with `needs_images()` decides itself),
asks the agent for one action per step, and records what was seen and done (an agent with `label(executed)` chooses
the recorded action: ExpertAgent records the expert's noise-free command). An agent is anything with `reset(env)`
and `act(obs) -> action`: `ExpertAgent` (a scripted expert reading privileged sim state) or `PolicyAgent` (a
callable obs -> action chunk, e.g. a ContextFlowClient's infer, run by a ChunkExecutor: sync, async or rtc, in
wall-clock real time when given a control rate).
"""

from __future__ import annotations

import math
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


class RealTimeClock:
    """Paces a loop at `hz` in wall-clock time, as a robot's controller runs: `tick()` before applying each action
    sleeps until that action's slot and returns how many whole slots were missed (the robot held its last command
    meanwhile); after a miss the schedule restarts from now."""

    def __init__(self, hz: float) -> None:
        self.dt = 1.0 / hz
        self.reset()

    def reset(self) -> None:
        self._due: float | None = None

    def tick(self) -> int:
        now = time.perf_counter()
        if self._due is None:  # the first action of an episode sets the schedule
            self._due = now + self.dt
            return 0
        late = now - self._due
        if late <= 0:
            time.sleep(-late)
            self._due += self.dt
            return 0
        missed = math.floor(late / self.dt)
        self._due = now + self.dt if missed else self._due + self.dt  # less than a slot late: caught up next
        return missed


class PolicyAgent:
    """Action chunks from `infer(obs) -> [H, action_dim]` (or an object with .infer and .metadata, e.g. a
    ContextFlowClient), run by a contextflow.client.ChunkExecutor in `mode` sync (replan every `replan_every`
    actions and wait), async or rtc (the next chunk requested in the background; rtc: real-time chunking).

    With `realtime_hz` the loop runs at that control rate in wall-clock time, so round trips cost what they cost a
    robot: `lost["waiting"]` counts the control slots missed while the executor waited for a chunk (after the
    episode's first), `lost["other"]` those missed because the sim itself ran slower than real time. `seed_for(t)`
    gives the flow-noise seed sent with the observation of step t (reproducible noise per step)."""

    def __init__(self, infer: Callable[[dict[str, Any]], np.ndarray] | Any, replan_every: int = 5, mode: str = "sync",
                 realtime_hz: float | None = None, seed_for: Callable[[int], int] | None = None,
                 rtc_jacobian: bool | None = None):
        from ..client import ChunkExecutor

        self.executor = ChunkExecutor(infer, replan_every=replan_every, mode=mode, control_hz=realtime_hz,
                                      rtc_jacobian=rtc_jacobian)
        self.replan_every, self.mode, self.seed_for = replan_every, mode, seed_for
        self.clock = RealTimeClock(realtime_hz) if realtime_hz else None
        self.actions: list[np.ndarray] = []
        self.lost = {"waiting": 0, "other": 0}

    def reset(self, env: SimEnv) -> None:
        self.executor.reset()
        if self.clock is not None:
            self.clock.reset()
        self.actions = []
        self.lost = {"waiting": 0, "other": 0}

    def needs_images(self) -> bool:
        return self.executor.needs_observation()

    def act(self, obs: dict[str, Any]) -> np.ndarray:
        if self.seed_for is not None and "images" in obs:  # rendered: the executor sends this one
            obs = {**obs, "seed": self.seed_for(self.executor.t)}
        waits = self.executor.wait_count
        action = self.executor.step(obs)
        if self.clock is not None:
            self.lost["waiting" if self.executor.wait_count > waits else "other"] += self.clock.tick()
        self.actions.append(action)
        return action

    def episode_stats(self) -> dict[str, Any]:
        """The episode's execution: action jumps at chunk switches and elsewhere, slots lost, requests, delays."""
        ex = self.executor
        a = np.stack(self.actions) if self.actions else np.zeros((0, 1), np.float32)
        jumps = np.abs(np.diff(a, axis=0)).mean(1) if len(a) > 1 else np.zeros(0)  # jumps[k] = |a_k+1 - a_k|
        chunk = np.array([c for _, c, _ in ex.trace])
        switch = chunk[1:] != chunk[:-1] if len(chunk) > 1 else np.zeros(0, bool)
        delays = [s.delay for s in list(ex.switches)[1:]]
        late = [s for s in ex.switches if s.sent_delay is not None and s.index > s.sent_delay]
        return {"switch_jump_sum": float(jumps[switch].sum()), "switches": int(switch.sum()),
                "other_jump_sum": float(jumps[~switch].sum()), "others": int((~switch).sum()),
                "lost_waiting": self.lost["waiting"], "lost_other": self.lost["other"], "requests": ex.requests,
                "chunks": len(ex.switches), "late_switches": len(late),  # spliced past the rows rtc froze
                "mean_delay": float(np.mean(delays)) if delays else 0.0,
                "mean_latency_ms": float(np.mean([s.latency_s for s in ex.switches]) * 1e3) if ex.switches else 0.0}

    def close(self) -> None:
        self.executor.close()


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
    labels: dict[str, list[np.ndarray]] = field(default_factory=dict)  # env.labels() per step (labels=True)
    calibration: dict[str, np.ndarray] = field(default_factory=dict)  # env.calibration() (fixed cameras)
    film: dict[str, list[np.ndarray]] = field(default_factory=dict)  # env.view(film) every step (film > 0)

    def to_episode(self) -> Episode:
        """The episode as a protocol `Episode` (needs a frame at every step: render_every=1)."""
        if len(self.image_steps) != self.steps:
            raise ValueError(f"an Episode needs a frame per step: {len(self.image_steps)} frames, {self.steps} steps")
        return Episode(images={cam: np.stack(frames) for cam, frames in self.images.items()},
                       state=np.stack(self.states), actions=np.stack(self.actions), prompt=self.prompt,
                       calibration=self.calibration)


def run_episode(env: SimEnv, episode_index: int, agent: Agent, render_every: int = 1,
                keep_images: bool = True, labels: bool = False, film: int = 0) -> EpisodeRecord:
    """Reset env to episode_index and run agent until env.done(); see the module docstring. With `labels`, the
    sim's privileged labels (`env.labels()`: object positions, segmentation) are recorded at every step; with
    `film` > 0, every step is also rendered for people at that size (`env.view`, rec.film: videos)."""
    start = time.perf_counter()
    env.reset(episode_index)
    agent.reset(env)
    rec = EpisodeRecord(prompt=env.prompt, episode_index=episode_index, calibration=env.calibration())
    while not env.done():
        if hasattr(agent, "needs_images"):
            render = agent.needs_images()
        else:
            render = render_every > 0 and rec.steps % render_every == 0
        obs = env.observation(render=render)
        action = np.asarray(agent.act(obs), dtype=np.float32)
        if render and keep_images:
            rec.image_steps.append(rec.steps)
            for cam, img in obs["images"].items():
                rec.images.setdefault(cam, []).append(img)
        for cam, frame in (env.view(film).items() if film else ()):  # before the action, as the observation
            rec.film.setdefault(cam, []).append(frame)
        for key, value in (env.labels().items() if labels else ()):  # every step, rendered or not
            rec.labels.setdefault(key, []).append(value)
        rec.states.append(np.asarray(obs["state"], dtype=np.float32))
        rec.actions.append(agent.label(action) if hasattr(agent, "label") else action)
        env.step(action)
        rec.steps += 1
    rec.success = bool(env.success())
    rec.seconds = time.perf_counter() - start
    return rec
