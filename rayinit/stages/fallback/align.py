"""The alignment of stage 3 (``rayinit.stages.fallback``): predicted cameras placed into the SfM model's
world by a similarity, and their intrinsics.

Aligning a prediction to a partial SfM model (``merge``): the prediction lives in its own normalised
world, so a similarity X_sfm = s Q X_pred + T is fitted (``rayinit.similarity``) on the images both have:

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
images of the same camera group (``InputImage.camera``; with one camera per image: of the same size)
-> the median of their pinhole intrinsics (a shared camera: its intrinsics, "sfm"); the file has an
EXIF 35 mm focal -> that focal, centred principal point; the median of the predicted focals of the
group's placed images is plausible (within ``focal_range`` times the longer side) -> that focal with
the group's median principal point; else COLMAP's prior, 1.2 x the longer side, centred. Images of one
group so share one K. (An untrained or early model's focal is the weakest of these, and the
refinement holds intrinsics fixed.) Where K was replaced, the rotation is re-fitted to the predicted
rays under that K (``geometry.rays_to_cameras_fixed_K``). ``intrinsics="predicted"`` keeps the
prediction's K.
"""

from __future__ import annotations

import logging

import numpy as np

from rayinit.conventions import intrinsics_matrix
from rayinit.image_set import DEFAULT_FOCAL
from rayinit.similarity import fit_similarity
from rayinit.solution import Solution

log = logging.getLogger("rayinit")

confs = {
    "default": {"intrinsics": "default", "focal_range": (0.2, 10.0), "refit_rotation": True,
                "min_spread": 0.2},
    "predicted": {"intrinsics": "predicted", "focal_range": (0.2, 10.0), "refit_rotation": False,
                  "min_spread": 0.2},
}


# ----------------------------------------------------------------------------------------------------
# combining SfM and the prediction


def _plausible_focal(K: np.ndarray, size: tuple[int, int], focal_range: tuple[float, float]) -> bool:
    longer = max(size)
    f = 0.5 * (K[0, 0] + K[1, 1])
    return bool(np.isfinite(K).all() and focal_range[0] * longer <= f <= focal_range[1] * longer)


def choose_intrinsics(conf: dict, prediction: dict, image_set, sfm: Solution | None,
                      place: np.ndarray) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """K (N, 3, 3) work pixels and distortion (N, 4) for the images in ``place`` (bool mask) per the
    module rules (distortion: that of the group's SfM camera, else none), and the rule used per image
    ("sfm", "exif", "predicted", "prior")."""
    predicted = np.array(prediction["K"], dtype=np.float64)
    K = predicted.copy()
    dist = np.zeros((len(image_set), 4))
    how = ["predicted"] * len(image_set)
    if conf["intrinsics"] == "predicted":
        return K, dist, how
    sizes = [tuple(im.work_size) for im in image_set]
    groups = [getattr(im, "camera", i) for i, im in enumerate(image_set)]
    singles = len(set(groups)) == len(groups)
    posed = np.flatnonzero(sfm.posed) if sfm is not None else np.zeros(0, int)
    for i in np.flatnonzero(place):
        same = [j for j in posed if (sizes[j] == sizes[i] if singles else groups[j] == groups[i])]
        W, H = sizes[i]
        exif = getattr(image_set[i], "exif_focal", None)
        if same:
            fx, fy = np.median(sfm.K[same, 0, 0]), np.median(sfm.K[same, 1, 1])
            cx, cy = np.median(sfm.K[same, 0, 2]), np.median(sfm.K[same, 1, 2])
            K[i], how[i] = intrinsics_matrix(fx, fy, cx, cy)[0], "sfm"
            dist[i] = np.median(sfm.dist[same], axis=0)
            continue
        if exif is not None:
            K[i], how[i] = intrinsics_matrix(exif, exif, W / 2, H / 2)[0], "exif"
            continue
        members = [j for j in np.flatnonzero(place) if groups[j] == groups[i]]
        f_pred = float(np.median([(predicted[j, 0, 0] + predicted[j, 1, 1]) / 2 for j in members]))
        if _plausible_focal(np.diag([f_pred, f_pred, 1.0]), sizes[i], conf["focal_range"]):
            cx, cy = np.median(predicted[members, 0, 2]), np.median(predicted[members, 1, 2])
            K[i] = intrinsics_matrix(f_pred, f_pred, cx, cy)[0]
        else:
            f = DEFAULT_FOCAL * max(W, H)
            K[i], how[i] = intrinsics_matrix(f, f, W / 2, H / 2)[0], "prior"
    return K, dist, how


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
    K, dist, how = choose_intrinsics(conf, prediction, image_set, sfm if use_sfm else None, place)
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
        sol.R[i], sol.t[i], sol.K[i], sol.dist[i] = R_al[i], t_al[i], K[i], dist[i]
        sol.sources[i] = "rays"
        sol.observations[i], sol.errors[i] = 0, np.nan
    sol.info = {**sol.info, "merge": info}
    return sol
