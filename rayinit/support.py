"""Match support: how far the matches of image pairs lie from the epipolar lines of given cameras, the one
loop (``sampson_per_pair``) behind the fallback's choice of sample (``match_consistency``), its guided
support and the refinement's choice of start (``pair_inliers``); ``GUIDE``, the conf both stages read;
``Starts``, the candidate solutions the fallback (stage 3) hands the refinement (stage 4);
``STRONG_INLIERS``, the verified inliers of a strong pair for both.

Cameras: world-to-camera OpenCV (``X_cam = R X + t``), K in pixels of the processing copies; matches in
those pixels (top-left pixel centre at (0.5, 0.5), as ``rayinit.database``).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rayinit.database import PairMatches
from rayinit.epipolar import fundamental_matrix, sampson_distances
from rayinit.record import Record
from rayinit.solution import Solution
from rayinit.verification import SCREENING

# which matches guide the prediction (rayinit.database.guidance_matches) and when a guided image counts
# as supported: at least min_inliers of its matches, and min_share of them, within inlier_px (Sampson,
# processing pixels) of the guided cameras' epipolar lines (a share, as a turn about the baseline's
# normal keeps many matches on their lines); stage 4 replaces the first start by another only where its
# refined cameras put at least min_gain more matches within inlier_px and support one of its images
GUIDE = {"min_verified": 15, "min_putative": 8, "max_per_pair": 400, "min_inliers": 30, "min_share": 0.5,
         "inlier_px": 2.0, "min_gain": 30}
# a strong verified pair: the fallback's choice among unguided samples reads the pairs with this many
# inliers, stage 4 keeps only such pairs for bundle adjustment
STRONG_INLIERS = 30


@dataclass
class Starts:
    """Stage 3's output: the candidate solutions in order (the first stays unless stage 4 finds another
    clearly better), per candidate the support of its predicted images (``fallback.guided_support``), the
    guidance matches, the matching database (None: no matches), the ``GUIDE`` conf the supports were
    measured by (stage 4 chooses by it) and stage 3's record."""

    candidates: dict[str, Solution]
    supports: dict[str, dict[int, dict]]
    pairs: list[PairMatches]
    database: Path | None
    verified_pairs: int
    screening: dict = field(default_factory=lambda: dict(SCREENING))  # the database's pair rule
    guide: dict = field(default_factory=lambda: dict(GUIDE))
    record: Record = field(default_factory=Record)


def sampson_per_pair(R: np.ndarray, t: np.ndarray, K: np.ndarray,
                     matches: Iterable[tuple[int, int, np.ndarray, np.ndarray]]) -> list[np.ndarray | None]:
    """World-to-camera OpenCV cameras R, t with K in processing pixels -> per pair (i, j, points of i,
    points of j) the Sampson distances (px) of its matches to the epipolar lines, None where the pair's
    fundamental matrix is not finite."""
    out = []
    for i, j, x_i, x_j in matches:
        F = fundamental_matrix(K[i], R[i], t[i], K[j], R[j], t[j])
        out.append(sampson_distances(F, x_i, x_j) if np.isfinite(F).all() else None)
    return out


def match_consistency(matches: list, R: np.ndarray, t: np.ndarray, K: np.ndarray) -> float:
    """World-to-camera OpenCV (R, t), K (work pixels) of all images -> the median over pairs of the median
    Sampson distance (px) of their verified matches (``database.verified_matches``); inf without
    matches."""
    per_pair = [float(np.median(d)) for d in sampson_per_pair(R, t, K, matches) if d is not None]
    return float(np.median(per_pair)) if per_pair else float("inf")


def pair_inliers(R: np.ndarray, t: np.ndarray, K: np.ndarray, pairs: list[PairMatches], inlier_px: float
                 ) -> list[int]:
    """World-to-camera OpenCV cameras R, t with K in processing pixels -> per guidance pair, its matches
    within ``inlier_px`` (Sampson, processing pixels) of their epipolar lines."""
    return [int(m.sum()) for m in pair_inlier_masks(R, t, K, pairs, inlier_px)]


def pair_inlier_masks(R: np.ndarray, t: np.ndarray, K: np.ndarray, pairs: list[PairMatches],
                      inlier_px: float) -> list[np.ndarray]:
    """``pair_inliers`` as a mask over each pair's matches (world-to-camera OpenCV R, t; K in processing
    pixels)."""
    distances = sampson_per_pair(R, t, K, ((p.i, p.j, p.points_i, p.points_j) for p in pairs))
    return [d < inlier_px if d is not None else np.zeros(len(p), dtype=bool)
            for p, d in zip(pairs, distances, strict=True)]
