"""Cameras and scenes in rayinit's internal convention (see ``rayinit.conventions``)."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from rayinit.conventions import camera_centers

CAMERA_MODELS = ("SIMPLE_PINHOLE", "PINHOLE", "OPENCV")
MAX_SIDE = 2**31  # image sides (pixels) a camera may have: below it, every int64 / int32 consumer holds them


@dataclass
class Cameras:
    """N pinhole cameras: world-to-camera ``R`` (N, 3, 3), ``t`` (N, 3), OpenCV axes; ``K`` (N, 3, 3) in
    pixels (top-left pixel centre at (0.5, 0.5)); ``sizes`` (N, 2) as (W, H); ``dist`` (N, 4) OpenCV
    k1, k2, p1, p2 (zeros for no distortion); ``models`` the COLMAP model name per camera."""

    R: np.ndarray
    t: np.ndarray
    K: np.ndarray
    sizes: np.ndarray
    dist: np.ndarray = None  # type: ignore[assignment]
    models: list[str] = None  # type: ignore[assignment]

    def __post_init__(self) -> None:
        self.R = np.asarray(self.R, dtype=np.float64).reshape(-1, 3, 3)
        n = len(self.R)
        self.t = np.asarray(self.t, dtype=np.float64).reshape(n, 3)
        self.K = np.asarray(self.K, dtype=np.float64).reshape(n, 3, 3)
        sizes = np.asarray(self.sizes).reshape(n, 2)
        side = sizes.astype(np.float64)
        fits = (side >= 1) & (side < MAX_SIDE)  # NaN fits nowhere
        if not fits.all():
            i = int(np.flatnonzero(~fits.all(axis=1))[0])
            raise ValueError(f"camera {i} has image size {sizes[i, 0]} x {sizes[i, 1]} pixels; "
                             f"each side must be 1 to {MAX_SIDE - 1}")
        self.sizes = sizes.astype(np.int64)
        self.dist = np.zeros((n, 4)) if self.dist is None else np.asarray(self.dist, np.float64).reshape(n, 4)
        if self.models is None:
            self.models = [default_model(k, d) for k, d in zip(self.K, self.dist, strict=True)]
        if len(self.models) != n or any(m not in CAMERA_MODELS for m in self.models):
            raise ValueError(f"camera models must be {n} of {CAMERA_MODELS}, got {self.models}")
        for name in ("R", "t", "K"):
            if not np.isfinite(getattr(self, name)).all():
                raise ValueError(f"camera {name} contains NaN or Inf")

    def __len__(self) -> int:
        return len(self.R)

    @property
    def centers(self) -> np.ndarray:
        """Camera centres in world coordinates (N, 3)."""
        return camera_centers(self.R, self.t)

    def subset(self, index) -> Cameras:
        """The cameras at ``index`` (indices, slice or boolean mask)."""
        idx = np.arange(len(self))[index]
        return Cameras(self.R[idx], self.t[idx], self.K[idx], self.sizes[idx], self.dist[idx],
                       [self.models[i] for i in idx])


def default_model(K: np.ndarray, dist: np.ndarray) -> str:
    """The simplest COLMAP camera model that represents (K, dist) exactly."""
    if np.any(dist != 0):
        return "OPENCV"
    return "SIMPLE_PINHOLE" if K[0, 0] == K[1, 1] else "PINHOLE"


@dataclass
class Scene:
    """A multi-view set: cameras (internal convention), absolute image paths, optional masks and points.

    ``points`` (M, 3) world coordinates and ``colors`` (M, 3) uint8, or None.
    """

    cameras: Cameras
    images: list[Path]
    masks: list[Path | None] | None = None
    points: np.ndarray | None = None
    colors: np.ndarray | None = None
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.images = [Path(p) for p in self.images]
        if len(self.images) != len(self.cameras):
            raise ValueError(f"{len(self.images)} images but {len(self.cameras)} cameras")
        if self.masks is not None and len(self.masks) != len(self.images):
            raise ValueError(f"{len(self.masks)} masks but {len(self.images)} images")

    def __len__(self) -> int:
        return len(self.images)

    @property
    def names(self) -> list[str]:
        return [p.name for p in self.images]

    def subset(self, index) -> Scene:
        """The views at ``index``; points are kept as they are."""
        idx = np.arange(len(self))[index]
        masks = None if self.masks is None else [self.masks[i] for i in idx]
        return replace(self, cameras=self.cameras.subset(idx), images=[self.images[i] for i in idx],
                       masks=masks)
