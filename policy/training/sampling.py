"""Samplers and dataset wrappers that make the data order resumable and the augmentation keyed per sample."""

from __future__ import annotations

from collections.abc import Iterator
from typing import NamedTuple

import torch
from torch.utils.data import Dataset, DistributedSampler

from policy.training.seeding import sample_seed


class SampleKey(NamedTuple):
    epoch: int
    index: int


class KeyedDataset(Dataset):
    """Wraps a map-style dataset so that ``dataset[SampleKey(epoch, i)]`` is ``base[i]`` drawn with the torch RNG
    seeded from (seed, epoch, i). ``policy.data.PolicyDataset`` seeds its augmentation from ``torch.initial_seed()``
    (it follows DataLoader's per-worker seeding), so this pins every sample's augmentation to its key, independent of
    loader workers, ranks and where a resumed run starts. The caller's RNG state is restored afterwards."""

    def __init__(self, base: Dataset, seed: int):
        self.base = base
        self.seed = int(seed)

    def __len__(self) -> int:
        return len(self.base)

    def __getitem__(self, key):
        epoch, index = key if isinstance(key, tuple) else (0, key)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(sample_seed(self.seed, int(epoch), int(index)))
            return self.base[int(index)]


class ResumableDistributedSampler(DistributedSampler):
    """DistributedSampler (shuffled with seed + epoch, padded to a multiple of the world size, strided per rank) that
    yields ``SampleKey(epoch, index)`` and can start part-way through an epoch (``set_position``)."""

    def __init__(self, dataset, num_replicas: int, rank: int, seed: int, shuffle: bool = True):
        super().__init__(dataset, num_replicas=num_replicas, rank=rank, shuffle=shuffle, seed=seed, drop_last=False)
        self.start = 0

    def set_position(self, epoch: int, start_sample: int = 0) -> None:
        """Epoch to draw, and how many of this rank's samples of it were already consumed."""
        if not 0 <= start_sample <= self.num_samples:
            raise ValueError(f"start_sample {start_sample} outside this rank's {self.num_samples} samples per epoch")
        self.set_epoch(epoch)
        self.start = start_sample

    def __iter__(self) -> Iterator[SampleKey]:
        indices = list(super().__iter__())[self.start :]
        return iter([SampleKey(self.epoch, int(i)) for i in indices])

    def __len__(self) -> int:
        return self.num_samples - self.start
