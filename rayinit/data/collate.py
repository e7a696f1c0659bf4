"""Batching samples with different numbers of views: a padding collate and an N-bucketing batch sampler.

Use both for training: ``NViewBatchSampler`` makes every batch hold samples of one N (no padding, no
attention mask needed, full-speed attention), and ``pad_collate`` stacks them; ``pad_collate`` alone
(with any sampler) pads to the largest N in the batch and marks the padding in ``valid`` (B, N), which
the model's attention and the loss must then honour.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from typing import Protocol

import numpy as np
import torch

# per-view tensors (first dimension N); padded rows repeat view 0 (valid geometry) except images (zeros)
VIEW_KEYS = ("images", "crop_boxes", "image_sizes", "ndc", "rays", "R", "t", "K", "valid", "view_ids")


def pad_collate(samples: Sequence[dict]) -> dict:
    """Samples of N_b views -> one batch padded to N = max N_b: per-view tensors (B, N, ...).

    Padded views have ``valid`` False and zero ``images``; their other per-view fields copy view 0 of
    their sample (so geometry on them never fails, but they must be masked out). Other tensors are
    stacked, everything else (scene ids) gathered in lists.
    """
    if not samples:
        raise ValueError("empty batch")
    n_max = max(len(s["valid"]) for s in samples)
    batch: dict = {}
    for key in samples[0]:
        values = [s[key] for s in samples]
        if key in VIEW_KEYS:
            batch[key] = torch.stack([_pad(v, n_max, key) for v in values])
        elif isinstance(values[0], torch.Tensor):
            batch[key] = torch.stack(values)
        else:
            batch[key] = list(values)
    return batch


def _pad(x: torch.Tensor, n: int, key: str) -> torch.Tensor:
    extra = n - len(x)
    if extra == 0:
        return x
    if key in ("images", "valid"):
        fill = torch.zeros((extra,) + tuple(x.shape[1:]), dtype=x.dtype)
    else:
        fill = x[:1].expand((extra,) + tuple(x.shape[1:]))
    return torch.cat([x, fill])


class _HasNumViews(Protocol):
    def __len__(self) -> int: ...

    def num_views(self, index: int) -> int: ...


class NViewBatchSampler(torch.utils.data.Sampler[list[int]]):
    """Batches of indices whose samples all have the same number of views (``dataset.num_views``).

    Indices are visited in order, or shuffled by ``seed`` and the epoch (``set_epoch``); each goes to
    its N's bucket and a bucket is yielded when full. Leftover partial buckets come last, unless
    ``drop_last``. Deterministic; use with ``pad_collate``.
    """

    def __init__(
        self, dataset: _HasNumViews, batch_size: int, shuffle: bool = False, seed: int = 0,
        drop_last: bool = False,
    ) -> None:
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.dataset, self.batch_size, self.shuffle = dataset, batch_size, shuffle
        self.seed, self.drop_last, self.epoch = seed, drop_last, 0
        self._len: dict[int, int] = {}

    def set_epoch(self, epoch: int) -> None:
        """Reshuffle for ``epoch`` and forward it to ``dataset.set_epoch`` (its draws then change too:
        with ``persistent_workers`` the workers' copies would not see it, so do not combine the two)."""
        self.epoch = epoch
        if hasattr(self.dataset, "set_epoch"):
            self.dataset.set_epoch(epoch)

    def _order(self) -> np.ndarray:
        n = len(self.dataset)
        if not self.shuffle:
            return np.arange(n)
        return np.random.default_rng([self.seed, self.epoch]).permutation(n)

    def __iter__(self) -> Iterator[list[int]]:
        buckets: dict[int, list[int]] = {}
        for i in self._order().tolist():
            bucket = buckets.setdefault(self.dataset.num_views(i), [])
            bucket.append(i)
            if len(bucket) == self.batch_size:
                yield bucket.copy()
                bucket.clear()
        if not self.drop_last:
            for n in sorted(buckets):
                if buckets[n]:
                    yield buckets[n]

    def __len__(self) -> int:
        """Number of batches (counts every index's N once per epoch; cached per epoch)."""
        if self.epoch not in self._len:
            counts: dict[int, int] = {}
            for i in range(len(self.dataset)):
                n = self.dataset.num_views(i)
                counts[n] = counts.get(n, 0) + 1
            if self.drop_last:
                self._len[self.epoch] = sum(c // self.batch_size for c in counts.values())
            else:
                self._len[self.epoch] = sum(-(-c // self.batch_size) for c in counts.values())
        return self._len[self.epoch]


def worker_init(worker_id: int) -> None:
    """``DataLoader(worker_init_fn=...)``: one torch thread per worker, and the global numpy / random
    generators seeded from the worker's torch seed (the datasets themselves draw only from per-index
    generators, so this guards third-party code only). It leaves OpenCV's thread count alone:
    ``cv2.setNumThreads`` in a forked worker deadlocks once the parent has used OpenCV's pool."""
    import random

    torch.set_num_threads(1)
    seed = torch.initial_seed() % 2**32
    np.random.seed(seed)  # noqa: NPY002 - the legacy global generator, for third-party code
    random.seed(seed)
