"""Relative poses of image pairs from their verified matches, chained into a start for the cameras: the
SfM checks' two-view evidence (``rayinit.stages.sfm.checks``) and the fallback's two-view start
(``rayinit.stages.fallback``).

Conventions: world-to-camera OpenCV poses (``X_cam = R X + t``), ``K`` in pixels of the processing
copies, pixels with the top-left pixel's centre at (0.5, 0.5) (as ``rayinit.database``). A relative pose
(i, j) maps camera i's frame to camera j's: ``X_j = R_ji X_i + t_ji``, |t_ji| = 1.

Why: the learned prior is at chance (BENCHMARKS section 5), and from a start at chance neither the
epipolar energy (``rayinit.guidance``) nor bundle adjustment (basin about 15 deg: starts
15-30 deg off end within 5 deg in about half the cases, ``rayinit.stages.refine``) finds the right
rotations. A pair with enough verified inliers fixes its relative rotation by itself
(its essential matrix under the current intrinsics): ``chain`` joins the strongest pairs in a maximum
spanning forest (by inliers) and places each tree onto the given cameras by the rotation and similarity
that fit them best, or onto the fixed cameras (SfM-posed) where the tree holds any. Images in no strong
pair keep the given pose. The result is a start for guidance and bundle adjustment, chosen or not by
how many matches it puts on their epipolar lines (``rayinit.run``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pycolmap

from rayinit.conventions import camera_centers, nearest_rotation, world_to_camera_from_centers
from rayinit.database import PairMatches

__all__ = ["RelativePose", "chain", "confs", "relative_poses"]

confs = {
    # relative poses on the verified inliers of general two-view geometries (a homography's matches,
    # PLANAR_OR_PANORAMIC, leave the essential matrix ambiguous): LO-RANSAC threshold in pixels, at least
    # min_inliers agreeing
    "default": {"configs": ("CALIBRATED", "UNCALIBRATED"), "min_inliers": 30, "threshold_px": 2.0, "seed": 0},
}


@dataclass(frozen=True)
class RelativePose:
    """Camera i's frame -> camera j's: ``X_j = R X_i + t`` (|t| = 1), from ``inliers`` matches."""

    i: int
    j: int
    R: np.ndarray
    t: np.ndarray
    inliers: int


def relative_poses(pairs: list[PairMatches], K: np.ndarray, conf: dict | None = None) -> list[RelativePose]:
    """Verified pairs (pixels of the processing copies), K (N, 3, 3) in the same pixels -> the relative
    pose of every pair of a geometry in ``configs`` where at least ``min_inliers`` matches agree
    (pycolmap: LO-RANSAC on the tangent Sampson error, then a non-linear refinement on the inliers).
    Putative (unverified) pairs are not used: they are mostly outliers."""
    cfg = {**confs["default"], **(conf or {})}
    options = pycolmap.RANSACOptions()
    options.max_error, options.random_seed = cfg["threshold_px"], cfg["seed"]
    out = []
    for p in pairs:
        if not p.verified or p.config not in cfg["configs"] or len(p) < cfg["min_inliers"]:
            continue
        cam_i, cam_j = _camera(K[p.i]), _camera(K[p.j])
        found = pycolmap.estimate_relative_pose(cam_i, p.points_i, cam_j, p.points_j, options)
        if found is None or found["num_inliers"] < cfg["min_inliers"]:
            continue
        refined = pycolmap.refine_relative_pose(found["cam2_from_cam1"], cam_i, p.points_i, cam_j,
                                                p.points_j, found["inlier_mask"])
        pose = (refined or found)["cam2_from_cam1"]
        t = np.asarray(pose.translation, dtype=np.float64)
        if np.linalg.norm(t) > 0:
            out.append(RelativePose(p.i, p.j, pose.rotation.matrix(), t / np.linalg.norm(t),
                                    int(found["num_inliers"])))
    return out


def _camera(K: np.ndarray) -> pycolmap.Camera:
    """A PINHOLE pycolmap camera of K (pixels, COLMAP's pixel convention as rayinit's)."""
    width, height = max(1, round(2 * K[0, 2])), max(1, round(2 * K[1, 2]))
    params = [K[0, 0], K[1, 1], K[0, 2], K[1, 2]]
    return pycolmap.Camera(model="PINHOLE", width=width, height=height, params=params)


def _forest(rel: list[RelativePose], n: int) -> list[list[RelativePose]]:
    """Maximum spanning forest by inliers (Kruskal): the edges of each tree of two or more images."""
    parent = list(range(n))

    def root(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    edges = []
    for r in sorted(rel, key=lambda r: -r.inliers):
        a, b = root(r.i), root(r.j)
        if a != b:
            parent[a] = b
            edges.append(r)
    trees: dict[int, list[RelativePose]] = {}
    for r in edges:
        trees.setdefault(root(r.i), []).append(r)
    return list(trees.values())


def _tree_poses(edges: list[RelativePose], first: int) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """One tree -> world-to-camera (R, t) of its images in a frame where ``first`` is (I, 0); unit
    baselines."""
    poses = {first: (np.eye(3), np.zeros(3))}
    todo = list(edges)
    while todo:
        for r in list(todo):
            if r.i in poses and r.j not in poses:
                R_i, t_i = poses[r.i]
                poses[r.j] = (r.R @ R_i, r.R @ t_i + r.t)
            elif r.j in poses and r.i not in poses:
                R_j, t_j = poses[r.j]
                R_ij, t_ij = r.R.T, -r.R.T @ r.t  # camera j's frame -> camera i's
                poses[r.i] = (R_ij @ R_j, R_ij @ t_j + t_ij)
            else:
                continue
            todo.remove(r)
    return poses


def chain(rel: list[RelativePose], R: np.ndarray, t: np.ndarray, fixed: np.ndarray | None = None
          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Relative poses, the current world-to-camera OpenCV R (N, 3, 3), t (N, 3) -> (R, t, placed):
    the images of each spanning tree re-posed by chaining its relative poses, the tree placed in the
    current world by the rotation that best fits the current rotations and the scale and offset that
    best fit the current centres (least squares), of the tree's ``fixed`` (N,) images where it has any
    (those keep their pose exactly), else of all its images. ``placed`` (N,) marks the re-posed images
    (not the fixed ones); the others keep the current pose."""
    n = len(R)
    fixed = np.zeros(n, bool) if fixed is None else np.asarray(fixed, bool)
    R_out, t_out, placed = R.copy(), t.copy(), np.zeros(n, bool)
    centres = camera_centers(R, t)
    for edges in _forest(rel, n):
        members = sorted({r.i for r in edges} | {r.j for r in edges})
        anchors = [i for i in members if fixed[i]] or members
        local = _tree_poses(edges, anchors[0])
        # world -> tree frame: a rotation Q with R_i = R_local_i Q, fitted on the anchors' rotations
        Q = nearest_rotation(sum(local[i][0].T @ R[i] for i in anchors))[0]
        y = {i: Q.T @ camera_centers(*local[i])[0] for i in members}  # tree-frame centres, world axes
        fit = anchors if len(anchors) >= 2 else members
        ys, cs = np.array([y[i] for i in fit]), centres[fit]
        spread = np.linalg.norm(ys - ys.mean(0), axis=1).mean()
        scale = np.linalg.norm(cs - cs.mean(0), axis=1).mean() / spread if spread > 1e-12 else 1.0
        if not scale > 0:
            scale = 1.0
        offset = cs.mean(0) - scale * ys.mean(0)
        for i in members:
            if fixed[i]:
                continue
            R_out[i] = local[i][0] @ Q
            t_out[i] = world_to_camera_from_centers(R_out[i], scale * y[i] + offset)[0]
            placed[i] = True
    return R_out, t_out, placed
