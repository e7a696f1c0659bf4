"""The per-image solution the stages pass along, and similarity alignment of predicted cameras to SfM.

``Solution`` holds one pose per input image (or none) with where it came from: ``"sfm"`` (registered
by incremental SfM), ``"rays"`` (the learned prediction, aligned to the SfM world where there is one),
``"rays+ba"`` (the prediction refined by bundle adjustment on the matches, see ``refine``).

Aligning a prediction to a partial SfM model (``merge``): the prediction lives in its own normalised
world, so a similarity X_sfm = s Q X_pred + T is fitted on the images both have:

- >= 3 common images whose centres span a plane (second singular value of the centred predicted
  centres >= ``min_spread`` = 0.2 times the first): Umeyama on the camera centres.
- 2 common images, or centres (nearly) on a line (a short arc of a hand-held capture): the centres
  fix the rotation only up to a spin about that line, so the rotation comes from the cameras'
  orientations instead: Q is the chordal mean of R_sfm_i^T R_pred_i over the common cameras (the
  predicted relative rotation is what the model is best at), the scale is the ratio of the SfM
  baseline to the predicted one (with more cameras: of the RMS spreads), and T puts the predicted
  centroid of the common cameras on the SfM one. Every other camera then keeps its predicted rotation
  and position relative to the common ones. (Measured: on a 6-view fox arc, spread ratio 0.09,
  Umeyama turned the placed camera by 1.4 deg, the rotation rule by < 0.5.)
- fewer than 2: no similarity (SfM gives no scale); the prediction is used alone.

Intrinsics of the placed images, first that applies (conf ``intrinsics="default"``): SfM registered
images of the same size -> the median of their pinhole intrinsics (usually the same camera); the file
has an EXIF 35 mm focal -> that focal, centred principal point; the predicted focal is plausible
(within ``focal_range`` times the longer side) -> the prediction's K; else COLMAP's prior, 1.2 x the
longer side, centred. (An untrained or early model's focal is the weakest of these, and the
refinement holds intrinsics fixed.) Where K was replaced, the rotation is re-fitted to the predicted
rays under that K (``geometry.rays_to_cameras_fixed_K``). ``intrinsics="predicted"`` keeps the
prediction's K.
"""

from __future__ import annotations

import copy
import logging
from dataclasses import dataclass, field

import numpy as np

from rayinit.conventions import apply_similarity, camera_centers, intrinsics_matrix, nearest_rotation
from rayinit.metrics import rotation_angle_deg, umeyama

log = logging.getLogger("rayinit")

SOURCES = ("sfm", "rays", "rays+ba")
NONE = "none"

confs = {
    "default": {"intrinsics": "default", "focal_range": (0.2, 10.0), "refit_rotation": True,
                "min_spread": 0.2},
    "predicted": {"intrinsics": "predicted", "focal_range": (0.2, 10.0), "refit_rotation": False,
                  "min_spread": 0.2},
}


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


def colmap_camera(K: np.ndarray, dist: np.ndarray, size: tuple[int, int], camera_id: int):
    """A pycolmap Camera holding K (pixels) and OpenCV k1 k2 p1 p2 exactly: PINHOLE without distortion,
    SIMPLE_RADIAL for a single k1 with fx = fy (what SfM estimates), else OPENCV."""
    import pycolmap

    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    d = np.asarray(dist, dtype=np.float64)
    if not np.any(d != 0):
        model, params = "PINHOLE", [fx, fy, cx, cy]
    elif np.all(d[1:] == 0) and np.isclose(fx, fy, rtol=1e-12):
        model, params = "SIMPLE_RADIAL", [fx, cx, cy, d[0]]
    else:
        model, params = "OPENCV", [fx, fy, cx, cy, *d]
    return pycolmap.Camera(model=model, width=int(size[0]), height=int(size[1]),
                           params=[float(p) for p in params], camera_id=int(camera_id))


def camera_intrinsics(camera) -> tuple[np.ndarray, np.ndarray]:
    """K (3, 3) and OpenCV k1 k2 p1 p2 of a pycolmap camera (pinhole, simple radial, radial, OpenCV)."""
    model, p = camera.model.name, [float(v) for v in camera.params]
    if model == "SIMPLE_PINHOLE":
        f, cx, cy, d = p[0], p[1], p[2], [0.0] * 4
        fx = fy = f
    elif model == "PINHOLE":
        fx, fy, cx, cy, d = p[0], p[1], p[2], p[3], [0.0] * 4
    elif model == "SIMPLE_RADIAL":
        fx = fy = p[0]
        cx, cy, d = p[1], p[2], [p[3], 0.0, 0.0, 0.0]
    elif model == "RADIAL":
        fx = fy = p[0]
        cx, cy, d = p[1], p[2], [p[3], p[4], 0.0, 0.0]
    elif model == "OPENCV":
        fx, fy, cx, cy, d = p[0], p[1], p[2], p[3], p[4:8]
    else:
        raise ValueError(f"camera model {model} is not supported (pinhole, simple radial, radial, OpenCV)")
    return intrinsics_matrix(fx, fy, cx, cy)[0], np.asarray(d, dtype=np.float64)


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
    """A Solution with the posed images of a pycolmap model (names = work names) and its points."""
    sol = Solution.empty(len(image_set))
    names = {name: i for i, name in enumerate(image_set.work_names)}
    for im in rec.images.values():
        if not im.has_pose or im.name not in names:
            continue
        i = names[im.name]
        pose = im.cam_from_world().matrix()
        sol.R[i], sol.t[i] = pose[:, :3], pose[:, 3]
        sol.K[i], sol.dist[i] = camera_intrinsics(rec.cameras[im.camera_id])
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


# ----------------------------------------------------------------------------------------------------
# similarity alignment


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
    baselines), translation = centroid to centroid ("rotations"). See the module docstring.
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


# ----------------------------------------------------------------------------------------------------
# combining SfM and the prediction


def _plausible_focal(K: np.ndarray, size: tuple[int, int], focal_range: tuple[float, float]) -> bool:
    longer = max(size)
    f = 0.5 * (K[0, 0] + K[1, 1])
    return bool(np.isfinite(K).all() and focal_range[0] * longer <= f <= focal_range[1] * longer)


def choose_intrinsics(conf: dict, prediction: dict, image_set, sfm: Solution | None,
                      place: np.ndarray) -> tuple[np.ndarray, list[str]]:
    """K (N, 3, 3) work pixels for the images in ``place`` (bool mask) per the module rules, and the rule
    used per image ("sfm", "exif", "predicted", "prior")."""
    K = np.array(prediction["K"], dtype=np.float64, copy=True)
    how = ["predicted"] * len(image_set)
    sizes = [tuple(im.work_size) for im in image_set]
    for i in np.flatnonzero(place):
        if conf["intrinsics"] == "predicted":
            continue
        same = [j for j in np.flatnonzero(sfm.posed) if sizes[j] == sizes[i]] if sfm is not None else []
        W, H = sizes[i]
        exif = getattr(image_set[i], "exif_focal", None)
        if same:
            fx, fy = np.median(sfm.K[same, 0, 0]), np.median(sfm.K[same, 1, 1])
            cx, cy = np.median(sfm.K[same, 0, 2]), np.median(sfm.K[same, 1, 2])
            K[i], how[i] = intrinsics_matrix(fx, fy, cx, cy)[0], "sfm"
        elif exif is not None:
            K[i], how[i] = intrinsics_matrix(exif, exif, W / 2, H / 2)[0], "exif"
        elif not _plausible_focal(K[i], sizes[i], conf["focal_range"]):
            f = 1.2 * max(W, H)
            K[i], how[i] = intrinsics_matrix(f, f, W / 2, H / 2)[0], "prior"
    return K, how


def _refit_rotations(prediction: dict, K: np.ndarray, which: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera OpenCV (R, t) of the predicted rays re-fitted under known K for images ``which``."""
    R, t = np.array(prediction["R"], dtype=np.float64), np.array(prediction["t"], dtype=np.float64)
    rays = prediction.get("rays")
    if rays is None or not which.any():
        return R, t
    import torch

    from rayinit.geometry import rays_to_cameras_fixed_K

    grid = int(round(np.sqrt(np.asarray(rays).shape[1])))
    idx = np.flatnonzero(which)
    Rf, tf = rays_to_cameras_fixed_K(torch.as_tensor(np.asarray(rays)[idx], dtype=torch.float64),
                                     torch.as_tensor(K[idx], dtype=torch.float64),
                                     torch.as_tensor(np.asarray(prediction["crop_boxes"])[idx],
                                                     dtype=torch.float64), grid)
    R[idx], t[idx] = Rf.numpy(), tf.numpy()
    return R, t


def merge(conf: dict, prediction: dict, image_set, sfm: Solution | None = None) -> Solution:
    """A predicted camera set (dict R, t, K in work pixels for all N images, world-to-camera OpenCV in the
    prediction's world) combined with a partial SfM solution: SfM poses are kept, the others placed by
    the similarity fitted on the common images (module docstring). Without SfM (or < 2 registered
    images): the prediction alone, in its own world."""
    conf = {**confs["default"], **conf}
    n = len(image_set)
    registered = sfm.posed if sfm is not None else np.zeros(n, dtype=bool)
    use_sfm = int(registered.sum()) >= 2
    place = ~registered if use_sfm else np.ones(n, dtype=bool)
    K, how = choose_intrinsics(conf, prediction, image_set, sfm if use_sfm else None, place)
    refit = place & np.array([h != "predicted" for h in how]) if conf["refit_rotation"] else np.zeros(n, bool)
    R_pred, t_pred = _refit_rotations(prediction, K, refit)
    info: dict = {"intrinsics": {image_set[i].name: how[i] for i in np.flatnonzero(place)}}
    if use_sfm:
        sol = sfm.copy()
        sim = fit_similarity(R_pred[registered], t_pred[registered], sfm.R[registered], sfm.t[registered],
                             conf["min_spread"])
        R_al, t_al = sim.apply(R_pred, t_pred)
        info["alignment"] = sim.summary()
        log.info("aligned the prediction to SfM on %d common images (%s): centre residual %.3f of the "
                 "spread, rotation residual %.1f deg", sim.n, sim.method, sim.center_residual,
                 sim.rotation_residual_deg)
    else:
        sol = Solution.empty(n)
        R_al, t_al = R_pred, t_pred
        info["alignment"] = None
    for i in np.flatnonzero(place):
        sol.R[i], sol.t[i], sol.K[i], sol.dist[i] = R_al[i], t_al[i], K[i], 0.0
        sol.sources[i] = "rays"
        sol.observations[i], sol.errors[i] = 0, np.nan
    sol.info = {**sol.info, "merge": info}
    return sol
