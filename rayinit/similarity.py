"""The similarity between two worlds of the same cameras (``fit_similarity``): the fallback places a
prediction into the SfM model's world with it (``rayinit.stages.fallback.align``), the refinement fits a
bundle-adjusted group back onto its start (``rayinit.stages.refine``).

World-to-camera OpenCV poses (``X_cam = R X + t``); the similarity maps X_dst = s Q X_src + T:

- >= 3 cameras whose centres span a plane (second singular value of the centred src centres >=
  ``min_spread`` times the first): Umeyama on the camera centres.
- 2 cameras, or centres (nearly) on a line: the centres fix the rotation only up to a spin about that
  line, so the rotation comes from the cameras' orientations instead: Q is the chordal mean of
  R_dst_i^T R_src_i, the scale the ratio of the dst baseline to the src one (with more cameras: of the
  RMS spreads), and T puts the src centroid on the dst one.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rayinit.conventions import apply_similarity, camera_centers, nearest_rotation
from rayinit.metrics import rotation_angle_deg, umeyama


@dataclass
class Similarity:
    """World similarity X_dst = scale * rotation @ X_src + translation, and how well it fitted."""

    scale: float
    rotation: np.ndarray
    translation: np.ndarray
    method: str = "umeyama"
    n: int = 0
    center_residual: float = 0.0  # RMS centre residual over the fitted cameras / their dst spread
    rotation_residual_deg: float = 0.0  # median angle between aligned and dst rotations

    def apply(self, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World-to-camera OpenCV (R, t) in the src world -> the same cameras in the dst world."""
        return apply_similarity(R, t, self.scale, self.rotation, self.translation)

    def apply_points(self, X: np.ndarray) -> np.ndarray:
        return self.scale * np.asarray(X, dtype=np.float64) @ self.rotation.T + self.translation

    def summary(self) -> dict:
        return {"method": self.method, "common_images": self.n, "scale": self.scale,
                "center_residual": self.center_residual, "rotation_residual_deg": self.rotation_residual_deg}


def mean_rotation(Rs: np.ndarray) -> np.ndarray:
    """Chordal L2 mean of rotations (N, 3, 3): the rotation nearest to their sum."""
    return nearest_rotation(np.sum(np.asarray(Rs, dtype=np.float64), axis=0))[0]


def fit_similarity(R_src: np.ndarray, t_src: np.ndarray, R_dst: np.ndarray, t_dst: np.ndarray,
                   min_spread: float = 0.2) -> Similarity:
    """World-to-camera OpenCV poses of the same N >= 2 cameras in two worlds -> the similarity src -> dst.

    Umeyama on the centres when N >= 3 and the centres span a plane (second singular value of the
    centred src centres >= ``min_spread`` times the first); otherwise (N = 2, collinear) rotation =
    chordal mean of R_dst_i^T R_src_i, scale = ratio of the centres' RMS spreads (N = 2: of the
    baselines), translation = centroid to centroid ("rotations"): the module docstring.
    """
    R_src, R_dst = np.asarray(R_src, np.float64), np.asarray(R_dst, np.float64)
    n = len(R_src)
    if n < 2:
        raise ValueError(f"a similarity needs at least 2 common cameras, got {n}")
    c_src, c_dst = camera_centers(R_src, t_src), camera_centers(R_dst, t_dst)
    a, b = c_src - c_src.mean(axis=0), c_dst - c_dst.mean(axis=0)
    sv = np.linalg.svd(a, compute_uv=False)
    if n >= 3 and sv[0] > 0 and sv[1] >= min_spread * sv[0]:
        s, Q, T = umeyama(c_src, c_dst, with_scale=True)
        method = "umeyama"
    else:
        Q = mean_rotation(np.transpose(R_dst, (0, 2, 1)) @ R_src)
        spread_src = float(np.sqrt(np.sum(a * a)))
        if spread_src <= 1e-12:
            raise ValueError("the common cameras' predicted centres coincide: no scale to align them")
        s = float(np.sqrt(np.sum(b * b))) / spread_src
        T = c_dst.mean(axis=0) - s * Q @ c_src.mean(axis=0)
        method = "rotations"
    sim = Similarity(float(s), Q, T, method, n)
    R_al, t_al = sim.apply(R_src, t_src)
    spread = float(np.sqrt(np.mean(np.sum(b * b, axis=1)))) or 1.0
    resid = camera_centers(R_al, t_al) - c_dst
    sim.center_residual = float(np.sqrt(np.mean(np.sum(resid**2, axis=1)))) / spread
    sim.rotation_residual_deg = float(np.median(rotation_angle_deg(np.transpose(R_al, (0, 2, 1)) @ R_dst)))
    return sim
