"""Relative poses from verified matches and their chaining into a start (rayinit.two_view)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation
from test_guidance import project, random_rig

from rayinit import metrics
from rayinit.conventions import camera_centers
from rayinit.database import PairMatches, by_pair
from rayinit.guidance import refine_cameras
from rayinit.two_view import chain, relative_poses


def rig_pairs(n: int, seed: int, noise_px: float = 0.0, outliers: float = 0.0
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[PairMatches]]:
    """Look-at cameras (world-to-camera OpenCV, K in pixels) and every pair's verified matches of 200
    points, with pixel noise and a share of outliers (random pixels)."""
    R, t, K, points = (np.asarray(x) for x in random_rig(n, seed))
    px = project(R, t, K, points)
    rng = np.random.default_rng(seed)
    pairs = []
    for i in range(n):
        for j in range(i + 1, n):
            p, q = px[i] + rng.normal(0, noise_px, px[i].shape), px[j] + rng.normal(0, noise_px, px[j].shape)
            bad = rng.random(len(p)) < outliers
            q[bad] = rng.uniform(0, 320, (bad.sum(), 2))
            pairs.append(PairMatches(i, j, p, q, verified=True, config="CALIBRATED"))
    return R, t, K, pairs


def test_relative_poses_are_the_true_ones():
    R, t, K, pairs = rig_pairs(4, seed=0, noise_px=0.3, outliers=0.2)
    rel = relative_poses(pairs, K)
    assert len(rel) == 6
    for r in rel:
        R_true = R[r.j] @ R[r.i].T
        t_true = t[r.j] - R_true @ t[r.i]
        assert metrics.rotation_angle_deg(r.R @ R_true.T) < 2.0  # 0.3 px noise, a narrow view
        assert np.degrees(np.arccos(np.clip(r.t @ t_true / np.linalg.norm(t_true), -1, 1))) < 2.0
        assert r.inliers >= 0.7 * len(pairs[0])


def test_putative_weak_and_homography_pairs_are_not_used():
    R, t, K, pairs = rig_pairs(3, seed=1)
    pairs[0] = PairMatches(pairs[0].i, pairs[0].j, pairs[0].points_i, pairs[0].points_j, verified=False)
    pairs[1] = PairMatches(pairs[1].i, pairs[1].j, pairs[1].points_i[:20], pairs[1].points_j[:20], True,
                           "CALIBRATED")
    assert [(r.i, r.j) for r in relative_poses(pairs, K)] == [(pairs[2].i, pairs[2].j)]
    p = pairs[2]
    pairs[2] = PairMatches(p.i, p.j, p.points_i, p.points_j, True, "PLANAR_OR_PANORAMIC")
    assert relative_poses(pairs, K) == []


@pytest.mark.parametrize("n", [3, 5, 8])
def test_chain_recovers_cameras_from_random_starts(n):
    """From random rotations and centres, the chained rotations are the true ones up to a rotation of the
    world; the chain's unit baselines leave centres off, and guidance on the matches then places them."""
    R, t, K, pairs = rig_pairs(n, seed=n, noise_px=0.3)
    R0 = Rotation.random(n, random_state=n).as_matrix()
    t0 = np.random.default_rng(n).normal(size=(n, 3))
    R1, t1, placed = chain(relative_poses(pairs, K), R0, t0)
    assert placed.all()
    assert metrics.relative_rotation_errors(R1, R).max() < 3.0
    out = refine_cameras(*(torch.as_tensor(x) for x in (R1, t1, K)), by_pair(pairs))
    scores = metrics.evaluate_cameras(out.R.numpy(), out.t.numpy(), R, t)
    assert scores["rot@15"] == 1.0 and scores["cc@0.1"] == 1.0


def test_chain_keeps_fixed_cameras_and_places_the_others_in_their_world():
    """Two fixed cameras at their true poses: they stay exactly; the others come out in their world
    (absolute rotations right, no similarity fitted), centres right after guidance with the fixed cameras
    held; an image in no pair keeps its pose."""
    n = 5
    R, t, K, pairs = rig_pairs(n, seed=3)
    pairs = [p for p in pairs if 4 not in (p.i, p.j)]
    fixed = np.array([True, True, False, False, False])
    R0 = Rotation.random(n, random_state=0).as_matrix()
    t0 = np.random.default_rng(0).normal(size=(n, 3))
    R0[fixed], t0[fixed] = R[fixed], t[fixed]
    R1, t1, placed = chain(relative_poses(pairs, K), R0, t0, fixed)
    assert placed.tolist() == [False, False, True, True, False]
    np.testing.assert_array_equal(R1[fixed], R[fixed])
    np.testing.assert_array_equal(t1[fixed], t[fixed])
    np.testing.assert_array_equal(R1[4], R0[4])
    for i in (2, 3):
        assert metrics.rotation_angle_deg(R1[i] @ R[i].T) < 0.5
    out = refine_cameras(*(torch.as_tensor(x) for x in (R1, t1, K)), by_pair(pairs), fixed=fixed)
    c, c1 = camera_centers(R, t), camera_centers(out.R.numpy(), out.t.numpy())
    scale = np.linalg.norm(c - c.mean(0), axis=1).mean()
    assert np.linalg.norm(c1[2:4] - c[2:4], axis=1).max() < 0.1 * scale
