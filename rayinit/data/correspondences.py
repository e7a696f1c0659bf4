"""Exact correspondences of rendered views: object pixels of one view lifted with its depth map to the
surface and projected into another, kept where that view sees the same surface (its depth agrees).

Cameras world-to-camera OpenCV, K in pixels; matches in rayinit pixels (top-left pixel centre at
(0.5, 0.5)), the convention of ``rayinit.guidance`` and ``rayinit.epipolar``. They separate a sampler
from a feature matcher: no SIFT, no outliers.
"""

from __future__ import annotations

import numpy as np

from rayinit.data.synthetic import SyntheticViews


def depth_matches(views: SyntheticViews, i: int, j: int, rng: np.random.Generator, n: int = 300,
                  tol: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """Up to ``n`` exact matches of views i -> j: points (M, 2) in view i and (M, 2) in view j, from
    random object pixels of view i whose surface point view j sees (depth within ``tol`` relative)."""
    cams, depth = views.cameras, views.depths
    h, w = depth.shape[1:]
    rows, cols = np.nonzero(views.masks[i] & (depth[i] > 0))
    if len(rows) == 0:
        return np.zeros((0, 2)), np.zeros((0, 2))
    pick = rng.choice(len(rows), min(n, len(rows)), replace=False)
    p = np.stack([cols[pick] + 0.5, rows[pick] + 0.5], axis=1)
    z = depth[i, rows[pick], cols[pick]]
    x_cam = np.linalg.solve(cams.K[i], np.concatenate([p, np.ones((len(p), 1))], 1).T).T * z[:, None]
    world = (x_cam - cams.t[i]) @ cams.R[i]
    x_j = world @ cams.R[j].T + cams.t[j]
    uvw = x_j @ cams.K[j].T
    q = uvw[:, :2] / np.where(np.abs(uvw[:, 2:]) > 1e-12, uvw[:, 2:], 1e-12)
    inside = (x_j[:, 2] > 0) & (q[:, 0] > 0) & (q[:, 0] < w) & (q[:, 1] > 0) & (q[:, 1] < h)
    qi = np.stack([np.clip(np.floor(q[:, 0]).astype(int), 0, w - 1),
                   np.clip(np.floor(q[:, 1]).astype(int), 0, h - 1)], axis=1)
    seen = np.abs(depth[j, qi[:, 1], qi[:, 0]] - x_j[:, 2]) < tol * np.abs(x_j[:, 2])
    keep = inside & seen
    return p[keep], q[keep]


def exact_matches(views: SyntheticViews, seed: int = 0, n: int = 300, min_matches: int = 8,
                  ids: list[int] | None = None) -> dict[tuple[int, int], tuple[np.ndarray, np.ndarray]]:
    """Exact matches of every pair of views ``ids`` (default all), keyed by positions (a, b) in ``ids``
    (a < b), pairs with fewer than ``min_matches`` left out."""
    rng = np.random.default_rng(seed)
    ids = list(range(len(views.images))) if ids is None else list(ids)
    out = {}
    for a in range(len(ids)):
        for b in range(a + 1, len(ids)):
            p, q = depth_matches(views, ids[a], ids[b], rng, n)
            if len(p) >= min_matches:
                out[(a, b)] = (p, q)
    return out
