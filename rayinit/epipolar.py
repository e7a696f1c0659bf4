"""Checking cameras against their images: OpenCV SIFT matches and their distance to the cameras'
epipolar lines (the demo's and the tests' check; independent of the pipeline's pycolmap SIFT features).

All pixel coordinates are in rayinit's convention (centre of the top-left pixel at (0.5, 0.5)), the one
of ``Cameras.K``; cv2 keypoints (centre at (0, 0)) are shifted by +0.5 on the way in.
"""

from __future__ import annotations

import os

import cv2
import numpy as np

from rayinit.scene import Scene

CV2_TO_INTERNAL_PX = 0.5  # internal pixel coordinate = cv2 pixel coordinate + 0.5

ImageLike = str | os.PathLike | np.ndarray


def _gray(image: ImageLike) -> np.ndarray:
    """An 8-bit grayscale image from a path or an array (H, W) / (H, W, 3|4) RGB(A) or gray."""
    if isinstance(image, np.ndarray):
        img = image
        if img.ndim == 3:
            img = cv2.cvtColor(img[..., :3], cv2.COLOR_RGB2GRAY)
        if img.dtype != np.uint8:
            img = np.clip(img * (255.0 if img.max() <= 1.0 else 1.0), 0, 255).astype(np.uint8)
        return img
    img = cv2.imread(os.fspath(image), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise FileNotFoundError(f"{image}: cannot read image")
    return img


def opencv_sift_matches(
    image_a: ImageLike, image_b: ImageLike, max_features: int = 4000, ratio: float = 0.75
) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV SIFT matches between two images (Lowe ratio test both ways + mutual nearest neighbours).

    Returns matched points (M, 2) of each image in the internal pixel convention (cv2 + 0.5).
    """
    sift = cv2.SIFT_create(nfeatures=max_features)
    kp_a, desc_a = sift.detectAndCompute(_gray(image_a), None)
    kp_b, desc_b = sift.detectAndCompute(_gray(image_b), None)
    if desc_a is None or desc_b is None or len(kp_a) < 2 or len(kp_b) < 2:
        return np.zeros((0, 2)), np.zeros((0, 2))
    matcher = cv2.BFMatcher(cv2.NORM_L2)

    def good(query: np.ndarray, train: np.ndarray) -> dict[int, int]:
        pairs = matcher.knnMatch(query, train, k=2)
        return {m[0].queryIdx: m[0].trainIdx for m in pairs
                if len(m) == 2 and m[0].distance < ratio * m[1].distance}

    ab, ba = good(desc_a, desc_b), good(desc_b, desc_a)
    pairs = [(ia, ib) for ia, ib in ab.items() if ba.get(ib) == ia]
    if not pairs:
        return np.zeros((0, 2)), np.zeros((0, 2))
    pts_a = np.array([kp_a[ia].pt for ia, _ in pairs], dtype=np.float64) + CV2_TO_INTERNAL_PX
    pts_b = np.array([kp_b[ib].pt for _, ib in pairs], dtype=np.float64) + CV2_TO_INTERNAL_PX
    return pts_a, pts_b


def undistort_points(pts: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Remove OpenCV k1 k2 p1 p2 distortion from pixels (M, 2) of a camera K; internal pixel convention
    in and out (a common shift of points and principal point cancels, so K is used as it is)."""
    pts = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
    dist = np.asarray(dist, dtype=np.float64).reshape(-1)
    if len(pts) == 0 or not np.any(dist != 0):
        return pts.copy()
    K = np.asarray(K, dtype=np.float64)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    out = cv2.undistortPoints(pts[:, None, :], K, dist, R=None, P=K, criteria=criteria)
    return out.reshape(-1, 2)


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def fundamental_matrix(
    K_a: np.ndarray, R_a: np.ndarray, t_a: np.ndarray, K_b: np.ndarray, R_b: np.ndarray, t_b: np.ndarray
) -> np.ndarray:
    """World-to-camera OpenCV (K, R, t) of views a, b -> F (3, 3) with x_b^T F x_a = 0 (pixels as in K)."""
    R_a, R_b = np.asarray(R_a, np.float64), np.asarray(R_b, np.float64)
    R = R_b @ R_a.T
    t = np.asarray(t_b, np.float64) - R @ np.asarray(t_a, np.float64)
    E = _skew(t) @ R
    return np.linalg.inv(K_b).T @ E @ np.linalg.inv(K_a)


def sampson_distances(F: np.ndarray, x_a: np.ndarray, x_b: np.ndarray) -> np.ndarray:
    """Sampson distances (M,) in pixels of matches x_a <-> x_b (M, 2) under F (x_b^T F x_a = 0)."""
    xa = np.concatenate([x_a, np.ones((len(x_a), 1))], axis=1)
    xb = np.concatenate([x_b, np.ones((len(x_b), 1))], axis=1)
    Fa, Fb = xa @ F.T, xb @ F
    num = np.sum(xb * Fa, axis=1) ** 2
    den = Fa[:, 0] ** 2 + Fa[:, 1] ** 2 + Fb[:, 0] ** 2 + Fb[:, 1] ** 2
    return np.sqrt(num / np.maximum(den, 1e-300))


def symmetric_epipolar_distance(F: np.ndarray, pts_a: np.ndarray, pts_b: np.ndarray) -> np.ndarray:
    """Mean of the distances of x_b to the line F x_a and of x_a to F^T x_b, per match (M,), pixels."""
    xa = np.concatenate([np.asarray(pts_a, np.float64).reshape(-1, 2), np.ones((len(pts_a), 1))], axis=1)
    xb = np.concatenate([np.asarray(pts_b, np.float64).reshape(-1, 2), np.ones((len(pts_b), 1))], axis=1)
    lines_b, lines_a = xa @ F.T, xb @ F
    num = np.abs(np.sum(xb * lines_b, axis=1))
    d_b = num / np.maximum(np.linalg.norm(lines_b[:, :2], axis=1), 1e-300)
    d_a = num / np.maximum(np.linalg.norm(lines_a[:, :2], axis=1), 1e-300)
    return 0.5 * (d_a + d_b)


def ransac_inliers(pts_a: np.ndarray, pts_b: np.ndarray, threshold_px: float = 1.0) -> np.ndarray:
    """Boolean mask (M,) of matches consistent with a RANSAC fundamental matrix (all False if < 8)."""
    if len(pts_a) < 8:
        return np.zeros(len(pts_a), dtype=bool)
    _, mask = cv2.findFundamentalMat(pts_a, pts_b, cv2.FM_RANSAC, threshold_px, 0.999)
    return np.zeros(len(pts_a), dtype=bool) if mask is None else mask.ravel().astype(bool)


def epipolar_errors(
    scene: Scene, i: int, j: int, matches: tuple[np.ndarray, np.ndarray] | None = None,
    ransac_px: float | None = 1.0, max_features: int = 4000,
) -> np.ndarray:
    """Symmetric epipolar distances (px) of OpenCV SIFT matches between views i and j under the scene's
    cameras (world-to-camera OpenCV), after undistorting the points; matches kept only if a RANSAC
    fundamental matrix of ``ransac_px`` accepts them (``None``: all). ``matches`` (internal pixels) skip
    SIFT."""
    if matches is None:
        matches = opencv_sift_matches(scene.images[i], scene.images[j], max_features=max_features)
    cams = scene.cameras
    pts_a = undistort_points(matches[0], cams.K[i], cams.dist[i])
    pts_b = undistort_points(matches[1], cams.K[j], cams.dist[j])
    if ransac_px is not None:
        keep = ransac_inliers(pts_a, pts_b, ransac_px)
        pts_a, pts_b = pts_a[keep], pts_b[keep]
    F = fundamental_matrix(cams.K[i], cams.R[i], cams.t[i], cams.K[j], cams.R[j], cams.t[j])
    return symmetric_epipolar_distance(F, pts_a, pts_b)
