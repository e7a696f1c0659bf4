"""Camera pose metrics (CO3D protocol of "Cameras as Rays").

Pose convention throughout: world-to-camera ``R`` (N, 3, 3) and ``t`` (N, 3), OpenCV axes, column
vectors, ``X_cam = R @ X_world + t``; camera centre ``c = -R^T t``.

* Rotation error of an ordered pair ``(i, j)``, ``i != j``: the angle of
  ``(R_j^pred R_i^pred^T)^T (R_j^gt R_i^gt^T)``. The relative rotation ``R_j R_i^T`` maps camera i's
  axes to camera j's and does not depend on the world frame. (``R_i^T R_j`` is the same quantity only
  for row-vector / transposed rotations such as PyTorch3D's; applied to column-vector rotations it is
  NOT invariant to the world frame.)
* Centre error: predicted centres aligned to the true ones by the least-squares similarity (Umeyama),
  distance divided by the scene scale = distance from the centroid of all true centres to the
  farthest true centre.
* Accuracy at a threshold counts errors strictly below it (``error < threshold``); ``inf`` and
  ``nan`` errors always fail.

Inputs may be numpy arrays, lists or torch tensors (converted with ``np.asarray``); outputs are numpy
arrays / Python floats in float64.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from rayinit import conventions

__all__ = [
    "ROTATION_AUC_THRESHOLDS",
    "CENTER_AUC_THRESHOLDS",
    "accuracy_curve",
    "auc",
    "camera_center_errors",
    "center_accuracy",
    "center_auc",
    "evaluate_cameras",
    "pair_indices",
    "relative_rotation_errors",
    "rotation_accuracy",
    "rotation_angle_deg",
    "rotation_auc",
    "umeyama",
]

#: Rotation AUC thresholds in degrees: 1, 2, ..., 180 (0 excluded, see :func:`rotation_auc`).
ROTATION_AUC_THRESHOLDS: np.ndarray = np.arange(1, 181, dtype=np.float64)
#: Centre AUC thresholds (fraction of scene scale): 0.05, 0.10, ..., 1.00 (0 excluded).
CENTER_AUC_THRESHOLDS: np.ndarray = np.round(np.arange(1, 21, dtype=np.float64) * 0.05, 12)


# ----------------------------------------------------------------------------------------------------
# input handling


def _to_numpy(x: Any) -> np.ndarray:
    """Array-like or torch tensor -> float64 numpy array (detached, on the CPU)."""
    if hasattr(x, "detach") and hasattr(x, "cpu"):  # torch tensor, without importing torch
        x = x.detach().cpu()
    return np.asarray(x, dtype=np.float64)


def _rotations(R: Any, name: str) -> np.ndarray:
    R = _to_numpy(R)
    if R.ndim != 3 or R.shape[1:] != (3, 3):
        raise ValueError(f"{name} must have shape (N, 3, 3), got {R.shape}")
    return R


def _vectors(v: Any, name: str, n: int | None = None) -> np.ndarray:
    v = _to_numpy(v)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {v.shape}")
    if n is not None and v.shape[0] != n:
        raise ValueError(f"{name} has {v.shape[0]} rows, expected {n}")
    return v


def _valid_mask(valid: Any | None, n: int) -> np.ndarray:
    if valid is None:
        return np.ones(n, dtype=bool)
    if hasattr(valid, "detach") and hasattr(valid, "cpu"):
        valid = valid.detach().cpu()
    mask = np.asarray(valid).astype(bool).reshape(-1)
    if mask.shape != (n,):
        raise ValueError(f"valid must have shape ({n},), got {mask.shape}")
    return mask


# ----------------------------------------------------------------------------------------------------
# rotations


def pair_indices(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Ordered pairs ``(i, j)``, ``i != j``, row-major (the order of :func:`relative_rotation_errors`).

    Returns two int arrays of length ``n * (n - 1)``.
    """
    i, j = np.nonzero(~np.eye(n, dtype=bool))
    return i, j


def rotation_angle_deg(M: Any) -> np.ndarray:
    """Rotation angle in degrees of rotation matrices ``M`` (..., 3, 3) (convention-free).

    ``atan2(|skew(M)| / 2, (trace(M) - 1) / 2)``: accurate for tiny angles, where
    ``arccos((trace - 1) / 2)`` loses everything below ~1e-8 rad, and near 180 degrees. The cosine is
    clipped to [-1, 1].
    """
    M = _to_numpy(M)
    cos = np.clip((np.trace(M, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    skew = np.stack(
        [M[..., 2, 1] - M[..., 1, 2], M[..., 0, 2] - M[..., 2, 0], M[..., 1, 0] - M[..., 0, 1]], axis=-1
    )
    sin = np.linalg.norm(skew, axis=-1) / 2.0
    return np.degrees(np.arctan2(sin, cos))


def relative_rotation_errors(R_pred: Any, R_gt: Any, valid: Any | None = None) -> np.ndarray:
    """Relative rotation errors (degrees) for world-to-camera, column-vector (OpenCV) rotations.

    For every ordered pair ``(i, j)``, ``i != j`` (order of :func:`pair_indices`), the angle of
    ``(R_j^pred R_i^pred^T)^T (R_j^gt R_i^gt^T)``. Invariant to any change of world frame of the
    prediction or of the truth. ``valid`` (N,) bool: pairs involving an invalid prediction get ``inf``.
    Returns shape ``(N * (N - 1),)``.
    """
    R_pred = _rotations(R_pred, "R_pred")
    R_gt = _rotations(R_gt, "R_gt")
    if R_pred.shape != R_gt.shape:
        raise ValueError(f"R_pred {R_pred.shape} and R_gt {R_gt.shape} differ in shape")
    n = R_gt.shape[0]
    mask = _valid_mask(valid, n)
    R_pred = np.where(mask[:, None, None], R_pred, np.eye(3))  # keep nan / garbage out of the maths
    i, j = pair_indices(n)
    rel_pred = R_pred[j] @ np.swapaxes(R_pred[i], -1, -2)
    rel_gt = R_gt[j] @ np.swapaxes(R_gt[i], -1, -2)
    err = rotation_angle_deg(np.swapaxes(rel_pred, -1, -2) @ rel_gt)
    err[~(mask[i] & mask[j])] = np.inf
    return err


def per_image_rotation_errors(R_pred: Any, R_gt: Any, valid: Any | None = None) -> np.ndarray:
    """Per image (N,): the median over the other valid images j of the relative-rotation error of the
    pair (i, j) (degrees, as :func:`relative_rotation_errors`; world-to-camera, column-vector rotations).
    ``inf`` for invalid images, ``nan`` where fewer than two images are valid."""
    R_gt = _rotations(R_gt, "R_gt")
    n = R_gt.shape[0]
    mask = _valid_mask(valid, n)
    err = relative_rotation_errors(R_pred, R_gt, valid=mask)
    i, j = pair_indices(n)
    out = np.full(n, np.inf)
    for k in np.flatnonzero(mask):
        pairs = err[(i == k) & mask[j]]
        out[k] = float(np.median(pairs)) if len(pairs) else np.nan
    return out


def rotation_accuracy(R_pred: Any, R_gt: Any, threshold: float = 15.0, valid: Any | None = None) -> float:
    """Fraction of ordered pairs with relative rotation error < ``threshold`` degrees.

    World-to-camera, column-vector (OpenCV) rotations; see :func:`relative_rotation_errors`.
    Returns 1.0 for N < 2 (no pairs).
    """
    err = relative_rotation_errors(R_pred, R_gt, valid=valid)
    return float(np.mean(err < threshold)) if err.size else 1.0


# ----------------------------------------------------------------------------------------------------
# centres


def umeyama(src: Any, dst: Any, with_scale: bool = True) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity ``dst ~ s R src + t`` (Umeyama 1991), points as rows (N, 3).

    Convention-free (plain 3-D points). ``R`` is always a proper rotation (det +1): when the best
    orthogonal fit would be a reflection, the sign of the smallest singular direction is flipped.
    ``s = 1`` when ``with_scale`` is False. Degenerate inputs:
    N = 2 (or collinear points): the rotation about the baseline is undetermined; a valid rotation
    that maps the baseline direction correctly is returned (the fit is still exact for N = 2).
    N = 1 or all ``src`` points equal: ``s = 1``, ``R = I``, ``t`` = difference of the centroids.
    Returns ``(s, R, t)`` with ``R`` (3, 3), ``t`` (3,).
    """
    src = _vectors(src, "src")
    dst = _vectors(dst, "dst", src.shape[0])
    if src.shape[0] == 0:
        raise ValueError("umeyama needs at least one point")
    mu_src, mu_dst = src.mean(axis=0), dst.mean(axis=0)
    a, b = src - mu_src, dst - mu_dst
    var_src = float(np.mean(np.sum(a * a, axis=1)))
    if var_src <= 0.0:
        return 1.0, np.eye(3), mu_dst - mu_src
    cov = b.T @ a / src.shape[0]
    U, S, Vt = np.linalg.svd(cov)
    d = np.ones(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        d[2] = -1.0
    R = (U * d) @ Vt
    s = float(np.sum(S * d) / var_src) if with_scale else 1.0
    t = mu_dst - s * R @ mu_src
    return s, R, t


def camera_center_errors(
    R_pred: Any, t_pred: Any, R_gt: Any, t_gt: Any, valid: Any | None = None
) -> np.ndarray:
    """Centre errors (N,) relative to scene scale, world-to-camera column-vector (OpenCV) poses.

    Predicted centres (of the valid cameras only) are aligned to the true ones with :func:`umeyama`
    (with scale); error = ``|s R c_pred + t - c_gt| / scene_scale``, scene scale = distance from the
    centroid of all N true centres to the farthest one. Invalid cameras get ``inf``. Zero for N = 1;
    raises ValueError when N >= 2 true centres coincide (scale 0).
    """
    R_gt = _rotations(R_gt, "R_gt")
    n = R_gt.shape[0]
    c_gt = conventions.camera_centers(R_gt, _vectors(t_gt, "t_gt", n))
    mask = _valid_mask(valid, n)
    R_pred = _rotations(R_pred, "R_pred")
    t_pred = _vectors(t_pred, "t_pred")
    if R_pred.shape[0] != n or t_pred.shape[0] != n:
        raise ValueError(f"predicted ({R_pred.shape[0]}, {t_pred.shape[0]}) and true ({n}) counts differ")
    # invalid cameras may hold nan / garbage: keep them out of the maths
    R_pred = np.where(mask[:, None, None], R_pred, np.eye(3))
    c_pred = conventions.camera_centers(R_pred, np.where(mask[:, None], t_pred, 0.0))
    err = np.full(n, np.inf)
    if n == 1:
        err[mask] = 0.0
        return err
    scale = float(np.max(np.linalg.norm(c_gt - c_gt.mean(axis=0), axis=1)))
    if not scale > 0.0:
        raise ValueError("true camera centres coincide: scene scale is zero")
    if mask.any():
        s, R, t = umeyama(c_pred[mask], c_gt[mask], with_scale=True)
        aligned = s * c_pred[mask] @ R.T + t
        err[mask] = np.linalg.norm(aligned - c_gt[mask], axis=1) / scale
    return err


def center_accuracy(
    R_pred: Any, t_pred: Any, R_gt: Any, t_gt: Any, threshold: float = 0.1, valid: Any | None = None
) -> float:
    """Fraction of cameras whose centre error (see :func:`camera_center_errors`) is < ``threshold``.

    World-to-camera, column-vector (OpenCV) poses. Trivially 1.0 for N = 2 (all valid).
    """
    return float(np.mean(camera_center_errors(R_pred, t_pred, R_gt, t_gt, valid=valid) < threshold))


# ----------------------------------------------------------------------------------------------------
# curves and AUC


def accuracy_curve(errors: Any, thresholds: Any) -> np.ndarray:
    """Accuracy (fraction of ``errors < threshold``) at each threshold; for plotting.

    Convention-free. ``inf`` / ``nan`` errors fail at every threshold. Empty errors give 1.0.
    """
    err = _to_numpy(errors).reshape(-1)
    thr = _to_numpy(thresholds).reshape(-1)
    if err.size == 0:
        return np.ones_like(thr)
    return np.mean(err[None, :] < thr[:, None], axis=1)


def auc(errors: Any, thresholds: Any) -> float:
    """Mean over ``thresholds`` of the accuracy at each (see :func:`accuracy_curve`)."""
    return float(np.mean(accuracy_curve(errors, thresholds)))


def rotation_auc(errors_deg: Any, max_deg: float = 180.0) -> float:
    """Rotation AUC: mean accuracy over thresholds 1, 2, ..., ``max_deg`` degrees (integers).

    Errors come from :func:`relative_rotation_errors` (world-to-camera, column-vector rotations).
    Threshold 0 is NOT included: with the strict ``error < threshold`` rule its accuracy is always 0,
    so perfect predictions (all errors 0) score exactly 1.0. ``max_deg=30`` gives the usual AUC@30.
    """
    return auc(errors_deg, np.arange(1, int(max_deg) + 1, dtype=np.float64))


def center_auc(errors: Any) -> float:
    """Centre AUC: mean accuracy over thresholds 0.05, 0.10, ..., 1.00 (20 values, 0 excluded).

    Errors come from :func:`camera_center_errors` (world-to-camera, column-vector poses), relative to
    scene scale; all errors 0 score exactly 1.0.
    """
    return auc(errors, CENTER_AUC_THRESHOLDS)


# ----------------------------------------------------------------------------------------------------
# convenience


def evaluate_cameras(
    R_pred: Any,
    t_pred: Any,
    R_gt: Any,
    t_gt: Any,
    rot_thresholds: Sequence[float] = (5, 15, 30),
    center_thresholds: Sequence[float] = (0.05, 0.1, 0.2),
    valid: Any | None = None,
) -> dict[str, Any]:
    """All metrics for one set of world-to-camera, column-vector (OpenCV) poses.

    ``valid`` (N,) bool marks cameras that have a prediction (e.g. images COLMAP registered); the
    others may hold anything (nan included): their pairs count as rotation failures and they count as
    centre failures (error ``inf``), and they are left out of the centre alignment.
    Returns keys ``"rot@{k:g}"``, ``"cc@{k:g}"`` (fractions), ``"rot_auc"`` (1..180 deg),
    ``"cc_auc"`` (0.05..1.0), ``"rot_errors"`` (N(N-1),) deg, ``"cc_errors"`` (N,), ``"n_cameras"``,
    ``"n_valid"``.
    """
    rot_err = relative_rotation_errors(R_pred, R_gt, valid=valid)
    cc_err = camera_center_errors(R_pred, t_pred, R_gt, t_gt, valid=valid)
    out: dict[str, Any] = {}
    for k in rot_thresholds:
        out[f"rot@{k:g}"] = float(accuracy_curve(rot_err, [k])[0])
    for k in center_thresholds:
        out[f"cc@{k:g}"] = float(accuracy_curve(cc_err, [k])[0])
    out["rot_auc"] = rotation_auc(rot_err)
    out["cc_auc"] = center_auc(cc_err)
    out["rot_errors"] = rot_err
    out["cc_errors"] = cc_err
    out["n_cameras"] = int(cc_err.shape[0])
    out["n_valid"] = int(_valid_mask(valid, cc_err.shape[0]).sum())
    return out
