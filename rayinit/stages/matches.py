"""Stage 2a: the one reader of the matching database the features stage writes: per image pair, its
verified two-view inliers and, where a pair has no usable verified geometry, its putative matches
(before geometric verification), for the checks (2b), the guidance and the two-view start (3) and
bundle adjustment (4).

Pixels of the processing copies, top-left pixel centre at (0.5, 0.5) (COLMAP's and rayinit's
convention). Putative matches hold outliers: they are meant for a robust energy
(``rayinit.guidance``), at a lower weight than verified ones.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import pycolmap

from rayinit.stages.images import ImageSet

# two-view geometries whose inliers say nothing about the relative pose
UNINFORMATIVE = ("UNDEFINED", "DEGENERATE", "WATERMARK", "MULTIPLE")


@dataclass
class PairMatches:
    """Matches of image ``i`` and image ``j`` (indices into the ImageSet): points (M, 2) in each;
    ``config`` the name of the verified two-view geometry (``pycolmap.TwoViewGeometryConfiguration``),
    empty for putative matches."""

    i: int
    j: int
    points_i: np.ndarray
    points_j: np.ndarray
    verified: bool
    config: str = ""

    def __len__(self) -> int:
        return len(self.points_i)


def by_pair(pairs: list[PairMatches]) -> dict[tuple[int, int], tuple[np.ndarray, np.ndarray]]:
    """{(i, j): (points of i, points of j)}: the form ``rayinit.guidance`` takes."""
    return {(p.i, p.j): (p.points_i, p.points_j) for p in pairs}


def guidance_matches(database: str | os.PathLike, image_set: ImageSet, min_verified: int = 15,
                     min_putative: int = 8, max_per_pair: int = 400, seed: int = 0) -> list[PairMatches]:
    """Per pair of ``image_set`` images: its verified inliers where it has at least ``min_verified`` of a
    pose-bearing geometry, else its putative matches where it has at least ``min_putative``; at most
    ``max_per_pair`` per pair (a seeded random subset). Pairs with neither are left out."""
    db = pycolmap.Database.open(str(database))
    try:
        index = {im.image_id: image_set.index(im.name) for im in db.read_all_images()
                 if im.name in image_set.work_names}
        keypoints = {iid: db.read_keypoints(iid)[:, :2].astype(np.float64) for iid in index}
        verified = {}
        for pair_id, geometry in zip(*db.read_two_view_geometries(), strict=True):
            name = pycolmap.TwoViewGeometryConfiguration(geometry.config).name
            inliers = np.asarray(geometry.inlier_matches).reshape(-1, 2)
            if name not in UNINFORMATIVE and len(inliers) >= min_verified:
                verified[pair_id] = (inliers, name)
        putative = dict(zip(*db.read_all_matches(), strict=True))
    finally:
        db.close()
    rng = np.random.default_rng(seed)
    out = []
    for pair_id in sorted(set(verified) | set(putative)):
        a, b = pycolmap.pair_id_to_image_pair(pair_id)
        if a not in index or b not in index:
            continue
        is_verified = pair_id in verified
        m, config = verified[pair_id] if is_verified else (np.asarray(putative[pair_id]).reshape(-1, 2), "")
        if not is_verified and len(m) < min_putative:
            continue
        if len(m) > max_per_pair:
            m = m[np.sort(rng.choice(len(m), max_per_pair, replace=False))]
        i, j = index[a], index[b]
        pi, pj = keypoints[a][m[:, 0]], keypoints[b][m[:, 1]]
        if i > j:
            i, j, pi, pj = j, i, pj, pi
        out.append(PairMatches(i, j, pi, pj, is_verified, config))
    return sorted(out, key=lambda p: (p.i, p.j))


def verified_matches(database: str | os.PathLike, image_set: ImageSet, min_inliers: int = 30,
                     drop_configs: tuple[str, ...] = ("DEGENERATE", "UNDEFINED", "WATERMARK"),
                     ) -> list[tuple[int, int, np.ndarray, np.ndarray]]:
    """Inlier matches of the verified pairs: (i, j, points of i (M, 2), points of j (M, 2)), indices into
    ``image_set``, pixels of the processing copies (top-left pixel centre (0.5, 0.5))."""
    db = pycolmap.Database.open(str(database))
    try:
        index = {im.image_id: image_set.index(im.name) for im in db.read_all_images()
                 if im.name in image_set.work_names}
        keypoints = {iid: db.read_keypoints(iid)[:, :2].astype(np.float64) for iid in index}
        ids, geometries = db.read_two_view_geometries()
    finally:
        db.close()
    out = []
    for pair_id, geometry in zip(ids, geometries, strict=True):
        a, b = pycolmap.pair_id_to_image_pair(pair_id)
        m = np.asarray(geometry.inlier_matches)
        config = pycolmap.TwoViewGeometryConfiguration(geometry.config).name
        if a not in index or b not in index or len(m) < min_inliers or config in drop_configs:
            continue
        out.append((index[a], index[b], keypoints[a][m[:, 0]], keypoints[b][m[:, 1]]))
    return out


def strong_inliers(database: str | os.PathLike) -> dict[int, int]:
    """Image id -> the verified inliers of all its pairs in ``database`` (pose-bearing or not)."""
    db = pycolmap.Database.open(str(database))
    try:
        ids, counts = db.read_two_view_geometry_num_inliers()
    finally:
        db.close()
    total: dict[int, int] = {}
    for pair_id, count in zip(ids, counts, strict=True):
        for iid in pycolmap.pair_id_to_image_pair(pair_id):
            total[iid] = total.get(iid, 0) + int(count)
    return total
