"""The per-image solution every stage passes along, and its conversion from a pycolmap model.

``Solution`` holds one pose per input image (or none) with where it came from: ``"sfm"`` (registered
by SfM), ``"rays"`` (the learned prediction, aligned to the SfM world where there is one), ``"rays+ba"``
(the prediction refined by bundle adjustment on the matches). Poses are world-to-camera, OpenCV axes,
K in the processing (work) pixels of the image set (top-left pixel centre (0.5, 0.5)).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field

import numpy as np
import pycolmap

from rayinit.conventions import camera_centers
from rayinit.io.colmap import posed_cameras

SOURCES = ("sfm", "rays", "rays+ba")
NONE = "none"



@dataclass
class Solution:
    """Cameras for the N images of an ImageSet, in processing (work) pixels.

    Poses: world-to-camera ``R`` (N, 3, 3), ``t`` (N, 3), OpenCV axes, one world for all posed images.
    ``K`` (N, 3, 3) in work pixels (top-left pixel centre (0.5, 0.5)); ``dist`` (N, 4) OpenCV k1 k2 p1 p2;
    ``sources[i]`` in SOURCES or "none" (no pose). ``points`` (M, 3) / ``colors`` (M, 3) uint8 the sparse
    points; ``observations`` / ``errors`` (N,) per image: 2-D points with a 3-D point, and their mean
    reprojection error in work pixels (NaN without). ``reconstruction``: the pycolmap model the points
    come from (image names = work names), kept for its tracks.
    """

    R: np.ndarray
    t: np.ndarray
    K: np.ndarray
    dist: np.ndarray
    sources: list[str]
    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    colors: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.uint8))
    observations: np.ndarray | None = None
    errors: np.ndarray | None = None
    reconstruction: object | None = None
    info: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        n = len(self.R)
        if self.observations is None:
            self.observations = np.zeros(n, dtype=np.int64)
        if self.errors is None:
            self.errors = np.full(n, np.nan)

    @classmethod
    def empty(cls, n: int) -> Solution:
        K = np.tile(np.eye(3), (n, 1, 1))
        return cls(np.tile(np.eye(3), (n, 1, 1)), np.zeros((n, 3)), K, np.zeros((n, 4)), [NONE] * n)

    def __len__(self) -> int:
        return len(self.R)

    @property
    def posed(self) -> np.ndarray:
        """Boolean mask (N,) of images with a pose."""
        return np.array([s != NONE for s in self.sources], dtype=bool)

    @property
    def centers(self) -> np.ndarray:
        return camera_centers(self.R, self.t)

    def scene_scale(self) -> float:
        """Distance from the centroid of the posed cameras to the farthest one (1 if they coincide)."""
        c = self.centers[self.posed]
        scale = float(np.max(np.linalg.norm(c - c.mean(axis=0), axis=1))) if len(c) else 0.0
        return scale if scale > 0 else 1.0

    def copy(self) -> Solution:
        rec, self.reconstruction = self.reconstruction, None
        try:
            out = copy.deepcopy(self)
        finally:
            self.reconstruction = rec
        out.reconstruction = rec
        return out


def reconstruction_stats(rec, image_set) -> tuple[np.ndarray, np.ndarray]:
    """Per image of ``image_set``: number of 2-D points with a 3-D point in ``rec`` in front of the camera
    and their mean reprojection error (pixels of the model, NaN without observations)."""
    n = len(image_set)
    obs, err = np.zeros(n, dtype=np.int64), np.full(n, np.nan)
    names = {name: i for i, name in enumerate(image_set.work_names)}
    points = rec.points3D
    for im in rec.images.values():
        if not im.has_pose or im.name not in names:
            continue
        seen = im.get_observation_points2D()
        if not len(seen):
            continue
        X = np.array([points[p.point3D_id].xyz for p in seen])
        xy = np.array([p.xy for p in seen])
        proj = rec.cameras[im.camera_id].img_from_cam(im.cam_from_world() * X)  # NaN behind the camera
        residuals = np.linalg.norm(proj - xy, axis=1)
        residuals = residuals[np.isfinite(residuals)]
        obs[names[im.name]] = len(residuals)
        if len(residuals):
            err[names[im.name]] = float(residuals.mean())
    return obs, err


def solution_from_reconstruction(rec, image_set, source: str = "sfm") -> Solution:
    """A Solution (world-to-camera OpenCV, K in the model's pixels) with the posed images of a pycolmap
    model (names = work names) and its points."""
    sol = Solution.empty(len(image_set))
    index = {name: i for i, name in enumerate(image_set.work_names)}
    names, cams = posed_cameras(rec)
    for k, name in enumerate(names):
        if name in index:
            i = index[name]
            sol.R[i], sol.t[i], sol.K[i], sol.dist[i] = cams.R[k], cams.t[k], cams.K[k], cams.dist[k]
            sol.sources[i] = source
    set_points(sol, rec, image_set)
    return sol


def set_points(sol: Solution, rec, image_set) -> None:
    """Take the points, colours, per-image statistics and tracks of ``rec`` into ``sol``."""
    ids = sorted(rec.point3D_ids())
    sol.points = np.array([rec.points3D[i].xyz for i in ids], dtype=np.float64).reshape(-1, 3)
    sol.colors = np.array([rec.points3D[i].color for i in ids], dtype=np.uint8).reshape(-1, 3)
    sol.observations, sol.errors = reconstruction_stats(rec, image_set)
    sol.reconstruction = rec


def linked_components(rec: pycolmap.Reconstruction, min_shared: int) -> list[set[int]]:
    """Groups of image ids connected by pairs sharing >= ``min_shared`` 3-D points (all posed images)."""
    shared: dict[tuple[int, int], int] = {}
    for point in rec.points3D.values():
        ids = sorted({el.image_id for el in point.track.elements})
        for a in range(len(ids)):
            for b in range(a + 1, len(ids)):
                key = (ids[a], ids[b])
                shared[key] = shared.get(key, 0) + 1
    parent = {iid: iid for iid in rec.images}

    def find(x: int) -> int:
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for (a, b), count in shared.items():
        if count >= min_shared:
            parent[find(a)] = find(b)
    groups: dict[int, set[int]] = {}
    for iid in rec.images:
        groups.setdefault(find(iid), set()).add(iid)
    return list(groups.values())


def shared_points(rec: pycolmap.Reconstruction, image_id: int, others: set[int]) -> int:
    """How many of the 3-D points image ``image_id`` sees are also seen by an image in ``others``."""
    points = rec.points3D
    return sum(1 for p in rec.images[image_id].points2D if p.has_point3D()
               and any(el.image_id in others for el in points[p.point3D_id].track.elements))
