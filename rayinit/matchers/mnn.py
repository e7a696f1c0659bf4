"""Mutual nearest neighbours of two images' descriptors (cosine similarity), for any extractor."""

from __future__ import annotations

import numpy as np

PACKAGES: dict[str, str] = {}


def weights(conf: dict) -> list[tuple[str, str]]:
    return []


class Matcher:
    """``conf``: ``min_cossim`` (a pair's similarity must exceed it; descriptors L2-normalised)."""

    def __init__(self, conf: dict):
        self.min_cossim = conf["min_cossim"]

    def __call__(self, f0: dict, f1: dict) -> np.ndarray:
        import torch

        d0, d1 = f0["descriptors"], f1["descriptors"]
        if len(d0) == 0 or len(d1) == 0:
            return np.zeros((0, 2), np.uint32)
        sim = d0 @ d1.T
        best1, best0 = sim.argmax(dim=1), sim.argmax(dim=0)
        rows = torch.arange(len(d0))
        keep = (best0[best1] == rows) & (sim.max(dim=1).values > self.min_cossim)
        return torch.stack([rows[keep], best1[keep]], 1).cpu().numpy().astype(np.uint32)
