"""An LRU memo of a frozen backbone's per-image features, keyed by a hash of each image's content."""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from collections.abc import Callable

import torch
from torch import Tensor


def image_key(image: Tensor) -> bytes:
    """A 16-byte digest of one image's dtype, shape and values."""
    h = hashlib.blake2b(f"{image.dtype} {tuple(image.shape)}".encode(), digest_size=16)
    h.update(image.detach().cpu().contiguous().numpy().tobytes())
    return h.digest()


class FeatureCache:
    """``cache(images, compute)`` = ``compute(images)`` (B, ...), each image's features computed at most
    once while it stays among the ``size`` most recently used; ``size`` <= 0 memoises nothing."""

    def __init__(self, size: int) -> None:
        if not isinstance(size, int) or isinstance(size, bool):
            raise ValueError(f"cache_size must be an int, got {size!r}")
        self.size = size
        self._store: OrderedDict[bytes, Tensor] = OrderedDict()

    def __len__(self) -> int:
        return len(self._store)

    def clear(self) -> None:
        self._store.clear()

    def __call__(self, images: Tensor, compute: Callable[[Tensor], Tensor]) -> Tensor:
        if self.size <= 0:
            return compute(images)
        keys = [image_key(im) for im in images]
        found = {k: self._store[k] for k in keys if k in self._store}
        todo: dict[bytes, int] = {}  # each new image once, even if the batch repeats it
        for i, k in enumerate(keys):
            if k not in found:
                todo.setdefault(k, i)
        if todo:
            fresh = compute(images[list(todo.values())])
            found.update((k, f.clone()) for k, f in zip(todo, fresh, strict=True))  # a view keeps its batch
        for k in keys:
            self._store[k] = found[k]
            self._store.move_to_end(k)
        while len(self._store) > self.size:
            self._store.popitem(last=False)
        return torch.stack([found[k] for k in keys]).to(images.device)
