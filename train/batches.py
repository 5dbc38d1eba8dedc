"""The training stream: in-context samples collated into micro-batches, split over the data-parallel processes."""

from __future__ import annotations

import torch

from ..model.batch import Collator, TrainBatch
from .aux import LabeledBatch, collate_labels
from .sampler import InContextSampler, collate


class MicroBatches(torch.utils.data.Dataset):
    """Item n = this process's n-th micro-batch: samples ((n * world + rank) * B + b) for b < B, collated (with
    their simulator labels when the sampler reads them)."""

    def __init__(self, sampler: InContextSampler, collator: Collator, batch_size: int, rank: int,
                 world: int) -> None:
        self.sampler, self.collator, self.b, self.rank, self.world = sampler, collator, batch_size, rank, world

    def __len__(self) -> int:
        return 1 << 62

    def sample_ids(self, n: int) -> range:
        start = (n * self.world + self.rank) * self.b
        return range(start, start + self.b)

    def __getitem__(self, n: int) -> TrainBatch | LabeledBatch:
        samples = [self.sampler.sample(k) for k in self.sample_ids(n)]
        batch = collate(samples, self.collator)
        if not self.sampler.labels:
            return batch
        cfg = self.collator.config
        return LabeledBatch(batch, collate_labels([s.labels for s in samples], cfg.cameras, cfg.image_size))
