"""In-context sampler: (observation at t, action chunk t..t+H-1, a demo of the same task from another episode).

Sample number k is a pure function of (seed, k): resuming at step s re-creates exactly the samples an
uninterrupted run would have drawn, with any number of processes or loader workers.

Samples come in groups of `samples_per_demo` that share one demo (the model encodes each distinct demo of a batch
once). A group draws an anchor frame uniformly over the training frames; its task picks the demo, a uniformly
drawn other episode of that task (the same episode when the task has only one: `demo_is_self` records it). The
group's further samples are frames of the task's episodes other than the demo's.

`prompt_dropout` is the fraction of groups whose prompt (the observation's and the demo's) is emptied: the task
is then told only by the demo, so training cannot ignore it (a seen task's prompt alone names it). `hold_last`
supervises the chunk rows past an episode's end with the held last action instead of masking them.

`shift` (pixels) augments images DrQ-style: each observation is padded by `shift` pixels (edge-replicated) and
cropped back at a random offset, and each group's demo frames share one such offset (a camera moved between the
demo and the run moves every demo frame alike). The model then cannot key on exact pixels of the few training
scenes. Offsets are drawn from (seed, k) like everything else, so resuming re-creates them.

`labels` adds each sample's simulator labels at its frame (`Sample.labels`, for train/aux.py; segmentation masks
get the observation's crop offset): {} for an episode from a dataset without them.

`demo_episodes` draws the demos from other episodes than the frames (validation: frames of held-out episodes,
demos from the training episodes of the same task, as a deployed robot meets a new configuration).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ..protocol import DemoSpec, Episode
from ..datasets import EpisodeStore


@dataclass
class Sample:
    observation: dict  # {"images": {cam: uint8 [H, W, 3]}, "state": f32 [Ds], "prompt": str}
    actions: np.ndarray  # f32 [H, Da]: actions t..t+H-1 in robot units, the last one repeated past the end
    action_mask: np.ndarray  # bool [H]: False past the episode's end
    demo: Episode  # subsampled by the protocol's DemoSpec
    episode: int  # reader position of the observation's episode
    frame: int  # t
    demo_episode: int
    demo_is_self: bool  # the task has a single training episode: the demo is the observation's own episode
    prompt_dropped: bool = False  # the prompt was emptied (observation and demo): the demo alone tells the task
    demo_offset: tuple[int, int] | None = None  # the demo frames' crop offset (shift augmentation), None: unshifted
    labels: dict | None = None  # simulator labels at frame t (sampler labels=True): {name: array}

    @property
    def chunk(self) -> np.ndarray:
        """The valid part of the chunk (what the model's collator pads and masks)."""
        return self.actions[self.action_mask]


class InContextSampler:
    def __init__(self, store: EpisodeStore, episodes: list[int], horizon: int, spec: DemoSpec, seed: int = 0,
                 samples_per_demo: int = 1, prompt_dropout: float = 0.0, hold_last: bool = False,
                 demo_episodes: list[int] | None = None, shift: int = 0, labels: bool = False) -> None:
        if not episodes:
            raise ValueError("sampler: no training episodes")
        if samples_per_demo < 1:
            raise ValueError("sampler: samples_per_demo must be >= 1")
        if not 0.0 <= prompt_dropout <= 1.0:
            raise ValueError(f"sampler: prompt_dropout must be in [0, 1], got {prompt_dropout}")
        if shift < 0:
            raise ValueError(f"sampler: shift must be >= 0 pixels, got {shift}")
        self.store, self.horizon, self.spec, self.seed = store, horizon, spec, seed
        self.samples_per_demo, self.prompt_dropout, self.hold_last = samples_per_demo, prompt_dropout, hold_last
        self.shift, self.labels = shift, labels
        self.episodes = list(episodes)
        infos = store.episodes
        self.lengths = np.array([infos[i].length for i in self.episodes], dtype=np.int64)
        self.cum = np.concatenate([[0], np.cumsum(self.lengths)])
        self.by_task: dict[str, list[int]] = {}
        for i in self.episodes:
            self.by_task.setdefault(infos[i].task, []).append(i)
        self.demos_by_task = self.by_task  # where a task's demos come from
        if demo_episodes is not None:
            self.demos_by_task = {}
            for i in demo_episodes:
                self.demos_by_task.setdefault(infos[i].task, []).append(i)
            lacking = sorted(set(self.by_task) - set(self.demos_by_task))
            if lacking:
                raise ValueError(f"sampler: no demo episode for task(s) {lacking[:3]}")
        self.single_episode_tasks = sorted(t for t, eps in self.by_task.items() if len(eps) == 1)

    @property
    def num_frames(self) -> int:
        return int(self.cum[-1])

    def _frame(self, rng: np.random.Generator, among: list[int] | None = None) -> tuple[int, int]:
        """A uniform frame over all training episodes, or over `among`: -> (episode, t)."""
        if among is None:
            g = int(rng.integers(self.num_frames))
            pos = int(np.searchsorted(self.cum, g, side="right") - 1)
            return self.episodes[pos], g - int(self.cum[pos])
        lengths = np.array([self.store.episodes[i].length for i in among])
        g = int(rng.integers(lengths.sum()))
        pos = int(np.searchsorted(np.cumsum(lengths), g, side="right"))
        return among[pos], g - int(lengths[:pos].sum())

    def plan(self, k: int) -> tuple[int, int, int]:
        """Sample k as (episode, t, demo episode), without reading any images."""
        group, member = divmod(k, self.samples_per_demo)
        rng = np.random.default_rng([self.seed, group])
        ep, t = self._frame(rng)
        task = self.store.episodes[ep].task
        same, demos = self.by_task[task], self.demos_by_task[task]
        others = [i for i in demos if i != ep]
        demo = others[int(rng.integers(len(others)))] if others else ep
        for _ in range(member):  # the group's later members: frames of the task's non-demo episodes
            pool = [i for i in same if i != demo] or [demo]
            ep, t = self._frame(rng, pool)
        return ep, t, demo

    def drops_prompt(self, k: int) -> bool:
        """Whether sample k's group trains without its prompt (its own stream: plans do not change with it)."""
        if self.prompt_dropout <= 0.0:
            return False
        group = k // self.samples_per_demo
        return bool(np.random.default_rng([self.seed, group, 1]).random() < self.prompt_dropout)

    def offsets(self, k: int) -> tuple[tuple[int, int], tuple[int, int]] | None:
        """Sample k's crop offsets (row, col) in [0, 2 * shift]: its observation's and its group's demo's."""
        if self.shift <= 0:
            return None
        hi = 2 * self.shift + 1
        obs = np.random.default_rng([self.seed, k, 2]).integers(hi, size=2)
        demo = np.random.default_rng([self.seed, k // self.samples_per_demo, 3]).integers(hi, size=2)
        return (int(obs[0]), int(obs[1])), (int(demo[0]), int(demo[1]))

    def sample(self, k: int) -> Sample:
        ep, t, demo_ep = self.plan(k)
        full = self.store.episode(ep)
        n = full.num_steps
        idx = np.arange(t, t + self.horizon)
        mask = np.ones(self.horizon, dtype=bool) if self.hold_last else idx < n
        drop = self.drops_prompt(k)
        demo = self.store.demo(demo_ep, self.spec)
        if drop:
            demo = replace(demo, prompt="", _hash=None)
        images = {cam: frames[t] for cam, frames in full.images.items()}
        offsets = self.offsets(k)
        if offsets is not None:
            images = {cam: shift_crop(im, self.shift, offsets[0]) for cam, im in images.items()}
            demo = replace(demo, images={cam: shift_crop(f, self.shift, offsets[1]) for cam, f in demo.images.items()},
                           _hash=None)
        obs = {"images": images, "state": full.state[t], "prompt": "" if drop else full.prompt}
        labels = None
        if self.labels:
            labels = {k: v[t] for k, v in self.store.labels(ep).items()}
            if offsets is not None:  # masks move with their images
                labels = {k: shift_crop(v[..., None], self.shift, offsets[0])[..., 0] if k.startswith("seg.") else v
                          for k, v in labels.items()}
        return Sample(obs, full.actions[np.minimum(idx, n - 1)], mask, demo, ep, t, demo_ep, demo_ep == ep, drop,
                      None if offsets is None else offsets[1], labels)


def shift_crop(images: np.ndarray, pad: int, offset: tuple[int, int]) -> np.ndarray:
    """Pad the last-but-one two axes ([..., H, W, C]) by `pad` edge pixels and crop H x W back at `offset`."""
    h, w = images.shape[-3], images.shape[-2]
    widths = [(0, 0)] * (images.ndim - 3) + [(pad, pad), (pad, pad), (0, 0)]
    r, c = offset
    return np.pad(images, widths, mode="edge")[..., r:r + h, c:c + w, :]


def collate(samples: list[Sample], collator) -> "object":
    """Samples -> the model's TrainBatch via its Collator (normalization, padding, masks live there); samples
    that share a demo episode (and whether its prompt was dropped, and its crop) share one demo entry."""
    demos, index, slot = [], [], {}
    for s in samples:
        key = (s.demo_episode, s.prompt_dropped, s.demo_offset)
        if key not in slot:
            slot[key] = len(demos)
            demos.append(s.demo.to_wire())
        index.append(slot[key])
    return collator.training([s.observation for s in samples], [s.chunk for s in samples], demos, index)
