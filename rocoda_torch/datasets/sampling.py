"""`RankSampler`: the epoch's shuffled order split across DistributedDataParallel ranks.

Like `torch.utils.data.DistributedSampler` (which also works with the Dataset: items depend only on
(seed, epoch, index)), with two differences a training script over augmented data wants: `pad=False`
gives every item of the epoch to exactly one rank (for evaluation passes, or with `drop_last` where ranks
may differ by one batch), and `set_epoch` also moves the Dataset to the epoch, so the order and the
augmentation draws cannot get out of step.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import Any

import numpy as np
import torch
from torch.utils.data import Sampler

SAMPLER_STREAM = 0xD15


class RankSampler(Sampler[int]):
    def __init__(
        self,
        dataset: Any,
        *,
        num_replicas: int | None = None,
        rank: int | None = None,
        shuffle: bool = True,
        seed: int = 0,
        pad: bool = True,
    ) -> None:
        if num_replicas is None or rank is None:
            import torch.distributed as dist

            if not (dist.is_available() and dist.is_initialized()):
                raise RuntimeError(
                    "RankSampler needs num_replicas and rank, or an initialised torch.distributed "
                    "process group"
                )
            num_replicas = dist.get_world_size() if num_replicas is None else num_replicas
            rank = dist.get_rank() if rank is None else rank
        if not (0 <= rank < num_replicas):
            raise ValueError(f"rank must be in [0, {num_replicas}), got {rank}")
        self.dataset = dataset
        self.num_replicas, self.rank = int(num_replicas), int(rank)
        self.shuffle, self.seed, self.pad = bool(shuffle), int(seed), bool(pad)
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)
        if hasattr(self.dataset, "set_epoch"):
            self.dataset.set_epoch(epoch)

    def _order(self) -> np.ndarray:
        n = len(self.dataset)
        if not self.shuffle:
            return np.arange(n)
        seed = np.random.SeedSequence([self.seed, self.epoch, SAMPLER_STREAM]).generate_state(1)[0]
        return torch.randperm(n, generator=torch.Generator().manual_seed(int(seed))).numpy()

    def __iter__(self) -> Iterator[int]:
        order = self._order()
        if self.pad:
            total = math.ceil(len(order) / self.num_replicas) * self.num_replicas
            order = np.resize(order, total)  # repeats the first items, as DistributedSampler does
        return iter(order[self.rank :: self.num_replicas].tolist())

    def __len__(self) -> int:
        n = len(self.dataset)
        if self.pad:
            return math.ceil(n / self.num_replicas)
        return len(range(self.rank, n, self.num_replicas))


__all__ = ["RankSampler"]
