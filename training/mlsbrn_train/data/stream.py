"""Deterministic sample streams for training.

Every training sample is a pure function of its global index ``i`` (and the seed): which image
(a seeded permutation per epoch for a COCO source, a scene seed for the synthetic source) and every
augmentation draw. Resuming at step ``s`` therefore restarts the stream at ``i = s * batch_size`` and
yields exactly what an uninterrupted run would have seen. With several DataLoader workers, worker ``k``
builds batches ``k, k + n, ...`` (the order in which DataLoader hands batches out).
"""

from __future__ import annotations

from typing import Callable, Iterator, Optional, Tuple

import numpy as np
import torch
from torch.utils.data import IterableDataset, get_worker_info

from ..config import AugmentConfig
from .sample import Sample
from .targets import to_targets
from .transforms import augment

SampleSource = Callable[[int], Sample]


def sample_rng(seed: int, index: int, stream: int = 0) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(stream), int(index)]))


class EpochPermutation:
    """Global index -> dataset index: each epoch visits all ``n`` items in a seeded order."""

    def __init__(self, n: int, seed: int) -> None:
        if n <= 0:
            raise ValueError("empty dataset")
        self.n, self.seed = n, seed
        self._cache: Tuple[int, Optional[np.ndarray]] = (-1, None)

    def __call__(self, i: int) -> int:
        epoch, pos = divmod(int(i), self.n)
        if self._cache[0] != epoch:
            self._cache = (epoch, sample_rng(self.seed, epoch, 1).permutation(self.n))
        return int(self._cache[1][pos])  # type: ignore[index]


class TrainStream(IterableDataset):
    """Infinite stream of ``(image, target)`` from a sample source, augmented, from ``start`` on."""

    def __init__(
        self,
        source: SampleSource,
        augment_cfg: Optional[AugmentConfig],
        seed: int,
        batch_size: int,
        start: int = 0,
    ) -> None:
        super().__init__()
        self.source, self.augment_cfg, self.seed = source, augment_cfg, seed
        self.batch_size, self.start = batch_size, start

    def item(self, i: int):
        s = self.source(i)
        if self.augment_cfg is not None:
            s = augment(s, self.augment_cfg, sample_rng(self.seed, i, 2))
        return to_targets(s)

    def __iter__(self) -> Iterator:
        info = get_worker_info()
        k, n = (info.id, info.num_workers) if info is not None else (0, 1)
        first_batch = self.start // self.batch_size
        b = first_batch + k
        torch.set_num_threads(1) if info is not None else None
        while True:
            for j in range(self.batch_size):
                yield self.item(b * self.batch_size + j)
            b += n
