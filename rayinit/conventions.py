"""Camera convention conversions: the only place where poses change convention.

Internal convention, used everywhere else in rayinit:
    world-to-camera ``R`` (N, 3, 3) and ``t`` (N, 3), ``X_cam = R @ X_world + t``, OpenCV camera axes
    (+x right, +y down, +z forward); ``K`` (N, 3, 3) in pixels of the full image, continuous pixel
    coordinates with the centre of the top-left pixel at (0.5, 0.5) (as COLMAP and nerfstudio), so a
    centred principal point is (W / 2, H / 2).

Every function here converts between that convention and one external one, batched over cameras,
in float64 numpy (``camera_centers`` also takes torch tensors). Each pair is an exact inverse (tested).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np

if TYPE_CHECKING:
    import torch

ArrayOrTensor = TypeVar("ArrayOrTensor", np.ndarray, "torch.Tensor")

OPENCV_TO_OPENGL = np.diag([1.0, -1.0, -1.0])  # flips camera y and z axes (its own inverse)
OPENCV_TO_PYTORCH3D = np.diag([-1.0, -1.0, 1.0])  # flips camera x and y axes (its own inverse)


def _is_tensor(a: Any) -> bool:
    """A torch tensor (duck-typed, so this module never imports torch)."""
    return hasattr(a, "detach") and hasattr(a, "device")


def _batch(a: np.ndarray, ndim: int) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    return a[None] if a.ndim == ndim else a


def camera_centers(R: ArrayOrTensor, t: ArrayOrTensor) -> ArrayOrTensor:
    """World-to-camera OpenCV (R, t) -> camera centres c = -R^T t, (N, 3); numpy or torch.

    The one definition: a torch tensor ``R`` gives a tensor of its dtype and device (autograd kept),
    anything else float64 numpy; (3, 3) / (3,) count as one camera. Only operations numpy and torch share
    (no torch import here), elementwise, so no matmul precision mode (TF32) applies.
    """
    if not _is_tensor(R):
        R, t = _batch(R, 2), _batch(t, 1)
    elif R.ndim == 2:
        R, t = R[None], t[None]
    if tuple(R.shape[-2:]) != (3, 3) or R.ndim != 3 or t.ndim != 2 or t.shape[-1] != 3:
        raise ValueError(f"camera_centers needs R (N, 3, 3) and t (N, 3), got {tuple(R.shape)} and "
                         f"{tuple(t.shape)}")
    return -(R[:, 0, :] * t[:, 0:1] + R[:, 1, :] * t[:, 1:2] + R[:, 2, :] * t[:, 2:3])


def world_to_camera_from_centers(R: np.ndarray, c: np.ndarray) -> np.ndarray:
    """World-to-camera rotation R and camera centres c -> translation t = -R c, (N, 3)."""
    R, c = _batch(R, 2), _batch(c, 1)
    return -np.einsum("nij,nj->ni", R, c)


def to_homogeneous(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """World-to-camera (R, t) -> 4x4 world-to-camera matrices (N, 4, 4), same axes."""
    R, t = _batch(R, 2), _batch(t, 1)
    M = np.tile(np.eye(4), (len(R), 1, 1))
    M[:, :3, :3], M[:, :3, 3] = R, t
    return M


# nerfstudio / instant-ngp / NeRF-synthetic: camera-to-world, OpenGL camera axes (+x right, +y up, +z back)


def to_opengl_c2w(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """World-to-camera OpenCV (R, t) -> camera-to-world OpenGL 4x4 (N, 4, 4) (nerfstudio, instant-ngp)."""
    R, t = _batch(R, 2), _batch(t, 1)
    c2w = np.tile(np.eye(4), (len(R), 1, 1))
    c2w[:, :3, :3] = np.transpose(R, (0, 2, 1)) @ OPENCV_TO_OPENGL
    c2w[:, :3, 3] = camera_centers(R, t)
    return c2w


def from_opengl_c2w(c2w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera-to-world OpenGL 4x4 or 3x4 (N, 3|4, 4) -> world-to-camera OpenCV (R, t).

    The rotation block is re-orthonormalised (nearest rotation, SVD) since files store it rounded.
    """
    c2w = _batch(c2w, 2)
    if c2w.shape[-2:] not in ((4, 4), (3, 4)):
        raise ValueError(f"camera-to-world matrices must be 4x4 or 3x4, got {c2w.shape[-2:]}")
    R = nearest_rotation(np.transpose(c2w[:, :3, :3] @ OPENCV_TO_OPENGL, (0, 2, 1)))
    return R, world_to_camera_from_centers(R, c2w[:, :3, 3])


def nearest_rotation(M: np.ndarray) -> np.ndarray:
    """Nearest proper rotations (Frobenius) to 3x3 matrices (N, 3, 3); raises on non-finite input."""
    M = _batch(M, 2)
    if not np.isfinite(M).all():
        raise ValueError("rotation matrices contain NaN or Inf")
    U, _, Vt = np.linalg.svd(M)
    D = np.tile(np.eye(3), (len(M), 1, 1))
    D[:, 2, 2] = np.sign(np.linalg.det(U @ Vt))
    return U @ D @ Vt


# COLMAP: world-to-camera, OpenCV axes, quaternion (qw, qx, qy, qz)


def rotmat_to_qvec(R: np.ndarray) -> np.ndarray:
    """Rotation matrices (N, 3, 3) -> unit quaternions (N, 4) in COLMAP order (qw, qx, qy, qz), qw >= 0."""
    from scipy.spatial.transform import Rotation  # here: scipy's import costs a run that never calls it

    q = Rotation.from_matrix(_batch(R, 2)).as_quat()  # x, y, z, w
    q = np.concatenate([q[:, 3:], q[:, :3]], axis=1)
    return q * np.where(q[:, :1] < 0, -1.0, 1.0)


def qvec_to_rotmat(q: np.ndarray) -> np.ndarray:
    """Quaternions (N, 4) in COLMAP order (qw, qx, qy, qz), any norm > 0 -> rotation matrices (N, 3, 3)."""
    q = _batch(q, 1)
    if (np.linalg.norm(q, axis=1) < 1e-12).any():
        raise ValueError("zero-norm quaternion")
    from scipy.spatial.transform import Rotation

    return Rotation.from_quat(np.concatenate([q[:, 1:], q[:, :1]], axis=1)).as_matrix()


def to_colmap(R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera OpenCV (R, t) -> COLMAP (qvec wxyz, tvec); COLMAP uses the same convention."""
    return rotmat_to_qvec(R), _batch(t, 1).copy()


def from_colmap(qvec: np.ndarray, tvec: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """COLMAP (qvec wxyz, tvec) world-to-camera -> internal world-to-camera OpenCV (R, t)."""
    return qvec_to_rotmat(qvec), _batch(tvec, 1).copy()


# PyTorch3D NDC cameras: row-vector X_cam = X_world @ R + T, camera axes +x left, +y up, +z forward


def to_pytorch3d(
    R: np.ndarray, t: np.ndarray, K: np.ndarray, image_sizes: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """World-to-camera OpenCV (R, t), K in pixels, image_sizes (N, 2) as (W, H) -> PyTorch3D NDC cameras.

    Returns (R_p3d, T_p3d, focal_ndc (N, 2), principal_point_ndc (N, 2)), with s = min(W, H):
    f_ndc = f_px * 2 / s and p_ndc = (W / 2 - c_x) * 2 / s, (H / 2 - c_y) * 2 / s.
    """
    R, t, K = _batch(R, 2), _batch(t, 1), _batch(K, 2)
    wh = _batch(image_sizes, 1)
    R_p3d = np.transpose(OPENCV_TO_PYTORCH3D @ R, (0, 2, 1))
    T_p3d = t @ OPENCV_TO_PYTORCH3D
    half_s = wh.min(axis=1, keepdims=True) / 2.0
    focal = np.stack([K[:, 0, 0], K[:, 1, 1]], axis=1) / half_s
    principal = (wh / 2.0 - np.stack([K[:, 0, 2], K[:, 1, 2]], axis=1)) / half_s
    return R_p3d, T_p3d, focal, principal


def from_pytorch3d(
    R_p3d: np.ndarray, T_p3d: np.ndarray, focal_ndc: np.ndarray, principal_ndc: np.ndarray,
    image_sizes: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """PyTorch3D NDC cameras (row-vector R, T; NDC focal and principal point) -> world-to-camera OpenCV
    (R, t) and K in pixels of images of size (W, H)."""
    R_p3d, T_p3d = _batch(R_p3d, 2), _batch(T_p3d, 1)
    focal, principal = _batch(focal_ndc, 1), _batch(principal_ndc, 1)
    wh = _batch(image_sizes, 1)
    if focal.shape[1] == 1:
        focal = np.repeat(focal, 2, axis=1)
    R = OPENCV_TO_PYTORCH3D @ np.transpose(R_p3d, (0, 2, 1))
    t = T_p3d @ OPENCV_TO_PYTORCH3D
    half_s = wh.min(axis=1, keepdims=True) / 2.0
    f_px = focal * half_s
    c_px = wh / 2.0 - principal * half_s
    K = intrinsics_matrix(f_px[:, 0], f_px[:, 1], c_px[:, 0], c_px[:, 1])
    return R, t, K


def intrinsics_matrix(fx, fy, cx, cy) -> np.ndarray:
    """Pinhole intrinsics (arrays of N, or scalars) -> K (N, 3, 3) in pixels, zero skew."""
    fx, fy, cx, cy = (np.atleast_1d(np.asarray(v, dtype=np.float64)) for v in (fx, fy, cx, cy))
    fx, fy, cx, cy = np.broadcast_arrays(fx, fy, cx, cy)
    K = np.zeros((len(fx), 3, 3))
    K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2], K[:, 2, 2] = fx, fy, cx, cy, 1.0
    return K


# LLFF poses_bounds.npy: rows (N, 17) = 3x5 [c2w columns (down, right, back) | centre | (H, W, f)], near, far

_OPENCV_FROM_LLFF_AXES = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


def to_llff(
    R: np.ndarray, t: np.ndarray, K: np.ndarray, image_sizes: np.ndarray, bounds: np.ndarray
) -> np.ndarray:
    """World-to-camera OpenCV (R, t), K (fx = fy, centred principal point), sizes (W, H), bounds (N, 2)
    (near, far) -> LLFF poses_bounds rows (N, 17). LLFF stores one focal and no principal point:
    raises ValueError where K cannot be represented exactly."""
    R, t, K = _batch(R, 2), _batch(t, 1), _batch(K, 2)
    wh, bounds = _batch(image_sizes, 1), _batch(bounds, 1)
    fx, fy, cx, cy = K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2]
    if not (np.allclose(fx, fy, rtol=1e-9) and np.allclose(np.stack([cx, cy], 1), wh / 2, atol=1e-6)):
        raise ValueError("LLFF needs fx == fy and a centred principal point")
    c2w_rot = np.transpose(R, (0, 2, 1)) @ _OPENCV_FROM_LLFF_AXES
    hwf = np.stack([wh[:, 1], wh[:, 0], fx], axis=1)[:, :, None]
    mats = np.concatenate([c2w_rot, camera_centers(R, t)[:, :, None], hwf], axis=2)
    return np.concatenate([mats.reshape(len(R), 15), bounds], axis=1)


def from_llff(
    poses_bounds: np.ndarray, image_sizes: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """LLFF poses_bounds rows (N, 17) -> world-to-camera OpenCV (R, t), K in pixels, sizes (W, H), bounds.

    If ``image_sizes`` (N, 2) as (W, H) differ from the stored (W, H) (downscaled image folders such as
    images_4), the focal length is scaled to them; the principal point is the image centre.
    """
    pb = np.asarray(poses_bounds, dtype=np.float64)
    if pb.ndim != 2 or pb.shape[1] != 17:
        raise ValueError(f"poses_bounds must have shape (N, 17), got {pb.shape}")
    if not np.isfinite(pb).all():
        raise ValueError("poses_bounds contains NaN or Inf")
    mats = pb[:, :15].reshape(-1, 3, 5)
    R = nearest_rotation(np.transpose(mats[:, :, :3] @ _OPENCV_FROM_LLFF_AXES, (0, 2, 1)))
    t = world_to_camera_from_centers(R, mats[:, :, 3])
    stored_wh = np.stack([mats[:, 1, 4], mats[:, 0, 4]], axis=1)
    wh = stored_wh if image_sizes is None else _batch(image_sizes, 1)
    scale = wh[:, 0] / stored_wh[:, 0]
    f = mats[:, 2, 4] * scale
    K = intrinsics_matrix(f, f, wh[:, 0] / 2.0, wh[:, 1] / 2.0)
    return R, t, K, wh, pb[:, 15:17].copy()


# Helpers to move a whole rig: world similarities applied to world-to-camera poses


def apply_similarity(
    R: np.ndarray, t: np.ndarray, scale: float, rotation: np.ndarray, translation: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera (R, t) in world A -> the same cameras in world B = s * rotation @ A + translation."""
    R, t = _batch(R, 2), _batch(t, 1)
    R_new = R @ np.asarray(rotation, dtype=np.float64).T
    c_new = scale * camera_centers(R, t) @ np.asarray(rotation, dtype=np.float64).T + translation
    return R_new, world_to_camera_from_centers(R_new, c_new)
