"""Cameras <-> ray bundles ("Cameras as Rays"), batched over cameras, in torch.

Conventions used throughout the project:

- Poses are world-to-camera: R (N, 3, 3), t (N, 3), OpenCV camera axes (x right, y down, z forward),
  X_cam = R X_world + t, camera centre c = -R^T t.
- K (N, 3, 3) is in pixels of the full (uncropped) image, continuous pixel coordinates in which the
  top-left pixel's centre is (0.5, 0.5) (COLMAP's), so a centred principal point is (W/2, H/2).
- Crop boxes (N, 4) are [x0, y0, x1, y1] in those pixel coordinates; the ray grid is grid x grid
  cells over the box, row-major, rows are y.
- A ray is a 6-vector <d, m> in world coordinates: unit direction d, moment m = p x d for any point
  p on the ray (the camera centre for all rays of one camera).

All functions keep the dtype (float32 or float64) and device of their inputs and loop over no rays.
Degenerate input raises ValueError with a message naming the problem.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor

from rayinit.conventions import camera_centers

__all__ = [
    "SceneSimilarity",
    "cameras_to_rays",
    "cell_centers",
    "denormalize_scene",
    "ndc_coordinates",
    "normalize_scene",
    "rays_to_cameras",
    "rays_to_cameras_centred",
    "rays_to_cameras_fixed_K",
    "rays_to_cameras_robust",
]


# ----------------------------------------------------------------------------------------------
# validation helpers


def _eps(x: Tensor) -> float:
    return torch.finfo(x.dtype).eps


def _require_float(name: str, x: Tensor) -> None:
    if not isinstance(x, Tensor):
        raise ValueError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if not x.is_floating_point():
        raise ValueError(f"{name} must be a floating-point tensor, got {x.dtype}")


def _require_finite(name: str, x: Tensor) -> None:
    if not bool(torch.isfinite(x).all()):
        raise ValueError(f"{name} contains NaN or Inf values")


def _require_shape(name: str, x: Tensor, shape: tuple[int | None, ...]) -> None:
    ok = x.ndim == len(shape) and all(s is None or s == d for s, d in zip(shape, x.shape, strict=True))
    if not ok:
        want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name} must have shape {want}, got {tuple(x.shape)}")


def _check_grid(grid: int) -> None:
    if not isinstance(grid, int) or grid < 1:
        raise ValueError(f"grid must be a positive int, got {grid!r}")


def _check_crop_boxes(crop_boxes: Tensor, n: int | None = None) -> None:
    _require_float("crop_boxes", crop_boxes)
    _require_shape("crop_boxes", crop_boxes, (n, 4))
    _require_finite("crop_boxes", crop_boxes)
    if bool(((crop_boxes[:, 2] <= crop_boxes[:, 0]) | (crop_boxes[:, 3] <= crop_boxes[:, 1])).any()):
        raise ValueError("crop_boxes must have x1 > x0 and y1 > y0 (empty crop box)")


def _check_pose(R: Tensor, t: Tensor) -> int:
    _require_float("R", R)
    _require_float("t", t)
    _require_shape("R", R, (None, 3, 3))
    n = R.shape[0]
    _require_shape("t", t, (n, 3))
    _require_finite("R", R)
    _require_finite("t", t)
    return n


def _check_K(K: Tensor, n: int) -> None:
    _require_float("K", K)
    _require_shape("K", K, (n, 3, 3))
    _require_finite("K", K)
    if bool((torch.linalg.det(K).abs() <= _eps(K) * K.abs().amax(dim=(-2, -1)) ** 3).any()):
        raise ValueError("K is singular")


def _split_rays(rays: Tensor, crop_boxes: Tensor, grid: int) -> tuple[Tensor, Tensor, Tensor]:
    """Validate rays against crop boxes; return unit d, moments rescaled alike, boxes like rays."""
    _require_float("rays", rays)
    _check_grid(grid)
    if rays.ndim != 3 or rays.shape[-1] != 6:
        raise ValueError(f"rays must have shape (N, P, 6), got {tuple(rays.shape)}")
    n, p = rays.shape[:2]
    if p < 4:
        raise ValueError(f"need at least 4 rays per camera, got {p}")
    if p != grid * grid:
        raise ValueError(f"rays have {p} rays per camera but grid={grid} implies {grid * grid}")
    _check_crop_boxes(crop_boxes, n)
    _require_finite("rays", rays)
    d, m = rays[..., :3], rays[..., 3:]
    norm = d.norm(dim=-1, keepdim=True)
    scale = norm.amax(dim=1, keepdim=True)
    if bool((norm <= 1e3 * torch.finfo(rays.dtype).tiny + _eps(rays) * scale).any()):
        raise ValueError("rays contain zero-norm directions (|d| ~ 0 relative to the camera's largest)")
    # <d, m> and <d, m> / |d| are the same line: keep the pair consistent when making d unit.
    return d / norm, m / norm, crop_boxes.to(rays)


def _check_weights(weights: Tensor | None, like: Tensor) -> Tensor:
    n, p = like.shape[:2]
    if weights is None:
        return torch.ones(n, p, dtype=like.dtype, device=like.device)
    _require_float("weights", weights)
    _require_shape("weights", weights, (n, p))
    _require_finite("weights", weights)
    if bool((weights < 0).any()):
        raise ValueError("weights must be non-negative")
    if bool(((weights > 0).sum(dim=1) < 4).any()):
        raise ValueError("need at least 4 rays with positive weight per camera")
    return weights.to(like)


# ----------------------------------------------------------------------------------------------
# pixel grids


def cell_centers(crop_boxes: Tensor, grid: int = 16) -> Tensor:
    """Pixel coordinates (N, grid*grid, 2) of the cell centres of a grid x grid split of each crop box.

    Cell (i, j) (row i along y, column j along x) is at
    (x0 + (j + 0.5)(x1 - x0)/grid, y0 + (i + 0.5)(y1 - y0)/grid); cells are listed row-major.
    """
    _check_grid(grid)
    _check_crop_boxes(crop_boxes)
    f = (torch.arange(grid, dtype=crop_boxes.dtype, device=crop_boxes.device) + 0.5) / grid
    fy, fx = torch.meshgrid(f, f, indexing="ij")  # (grid, grid), rows are y
    x0, y0, x1, y1 = crop_boxes.unbind(-1)
    x = x0[:, None] + fx.reshape(1, -1) * (x1 - x0)[:, None]
    y = y0[:, None] + fy.reshape(1, -1) * (y1 - y0)[:, None]
    return torch.stack([x, y], dim=-1)


def ndc_coordinates(crop_boxes: Tensor, image_sizes: Tensor, grid: int = 16) -> Tensor:
    """Cell centres (N, grid*grid, 2) in PyTorch3D NDC of the uncropped image (+X left, +Y up).

    image_sizes is (N, 2) as (W, H); with s = min(W, H): x_ndc = (W/2 - x) 2/s, y_ndc = (H/2 - y) 2/s.
    """
    xy = cell_centers(crop_boxes, grid)
    sizes = torch.as_tensor(image_sizes, dtype=crop_boxes.dtype, device=crop_boxes.device)
    _require_shape("image_sizes", sizes, (crop_boxes.shape[0], 2))
    _require_finite("image_sizes", sizes)
    if bool((sizes <= 0).any()):
        raise ValueError("image_sizes must be positive")
    s = sizes.amin(dim=-1)[:, None, None]
    return (sizes[:, None, :] / 2 - xy) * (2 / s)


# ----------------------------------------------------------------------------------------------
# cameras -> rays


def cameras_to_rays(R: Tensor, t: Tensor, K: Tensor, crop_boxes: Tensor, grid: int = 16) -> Tensor:
    """World-to-camera (X_cam = R X + t, OpenCV) pinhole cameras -> Pluecker rays (N, grid*grid, 6).

    For cell centre u = [x, y, 1] (full-image pixels): d = normalize(R^T K^-1 u), m = c x d, c = -R^T t.
    """
    n = _check_pose(R, t)
    _check_K(K, n)
    _check_crop_boxes(crop_boxes, n)
    xy = cell_centers(crop_boxes.to(R.dtype), grid)
    u = torch.cat([xy, torch.ones_like(xy[..., :1])], dim=-1)  # (N, P, 3)
    d_cam = torch.linalg.solve(K.to(R.dtype), u.transpose(1, 2))  # (N, 3, P)
    d = torch.nn.functional.normalize((R.transpose(1, 2) @ d_cam).transpose(1, 2), dim=-1)
    c = camera_centers(R, t)
    m = torch.linalg.cross(c[:, None, :].expand_as(d), d, dim=-1)
    return torch.cat([d, m], dim=-1)


# ----------------------------------------------------------------------------------------------
# rays -> cameras: building blocks


def _skew(v: Tensor) -> Tensor:
    """Cross-product matrices [v]_x (..., 3, 3) with [v]_x w = v x w."""
    z = torch.zeros_like(v[..., 0])
    x, y, w = v.unbind(-1)
    return torch.stack(
        [torch.stack([z, -w, y], -1), torch.stack([w, z, -x], -1), torch.stack([-y, x, z], -1)], -2
    )


def _fit_centers(d: Tensor, m: Tensor, w: Tensor) -> Tensor:
    """Weighted least-squares centre argmin_p sum w ||p x d - m||^2 for unit d: (N, 3).

    Normal equations: sum w (I - d d^T) p = sum w (d x m).
    """
    eye = torch.eye(3, dtype=d.dtype, device=d.device)
    wd = w[..., None] * d
    A = w.sum(1)[:, None, None] * eye - torch.einsum("npi,npj->nij", wd, d)
    b = torch.einsum("npi->ni", torch.linalg.cross(wd, m, dim=-1))
    ev = torch.linalg.eigvalsh(A)
    bad = ev[:, 0] <= 100 * _eps(d) * ev[:, 2].clamp_min(torch.finfo(d.dtype).tiny)
    if bool(bad.any()):
        idx = torch.nonzero(bad).flatten().tolist()
        raise ValueError(
            f"ray directions are all (nearly) parallel for camera(s) {idx}: "
            "the centre system is rank-deficient"
        )
    return torch.linalg.solve(A, b[..., None])[..., 0]


def _pixel_conditioner(u: Tensor) -> tuple[Tensor, Tensor]:
    """Hartley normalisation T (N, 3, 3) of homogeneous pixels (centroid to 0, mean distance sqrt(2))
    and its inverse."""
    mu = u[..., :2].mean(1)
    rho = (u[..., :2] - mu[:, None]).norm(dim=-1).mean(1)
    s = 2**0.5 / rho
    T = torch.zeros(u.shape[0], 3, 3, dtype=u.dtype, device=u.device)
    T_inv = torch.zeros_like(T)
    T[:, 0, 0] = T[:, 1, 1] = s
    T[:, :2, 2] = -s[:, None] * mu
    T_inv[:, 0, 0] = T_inv[:, 1, 1] = 1 / s
    T_inv[:, :2, 2] = mu
    T[:, 2, 2] = T_inv[:, 2, 2] = 1
    return T, T_inv


def _direction_conditioner(d: Tensor, w: Tensor) -> tuple[Tensor, Tensor]:
    """Conditioning T_d and its inverse (N, 3, 3) for unit directions used as homogeneous points.

    A reflection maps the weighted mean direction to +z (so the weighted mean of x, y is zero), then
    x, y are scaled so their RMS relative to z is 1 per axis: the analogue of Hartley's normalisation
    that never divides by a direction's z (robust to stray directions).
    """
    n = d.shape[0]
    a = (w[..., None] * d).sum(1)
    ez = torch.zeros_like(a)
    ez[:, 2] = 1
    a = torch.where(a.norm(dim=-1, keepdim=True) > 0, a, ez)
    a = torch.nn.functional.normalize(a, dim=-1)
    flip = a[:, 2:3] >= 0
    v = torch.where(flip, a + ez, a - ez)  # |v| >= 1
    eye = torch.eye(3, dtype=d.dtype, device=d.device).expand(n, 3, 3)
    house = eye - 2 * v[:, :, None] * v[:, None, :] / (v * v).sum(-1)[:, None, None]
    Q = torch.where(flip[..., None], -house, house)  # symmetric orthogonal, Q a = +z
    q = d @ Q  # (Q d)^T = d^T Q since Q is symmetric
    num = (w * (q[..., :2] ** 2).sum(-1)).sum(1)
    den = 2 * (w * q[..., 2] ** 2).sum(1)
    sigma = (num / den.clamp_min(torch.finfo(d.dtype).tiny)).sqrt().clamp_min(_eps(d))
    S = torch.ones(n, 3, dtype=d.dtype, device=d.device)
    S[:, :2] = 1 / sigma[:, None]
    return S[:, :, None] * Q, Q / S[:, None, :]


def _fit_homography(u: Tensor, d: Tensor, w: Tensor) -> tuple[Tensor, Tensor]:
    """Weighted, normalised DLT: H (N, 3, 3), unit Frobenius norm, with d ~ H u, and H^-1 up to scale.

    Minimises sum_i w_i ||d'_i x H' u'_i||^2 over conditioned unit d', u' (three rows per ray, rank 2,
    so no row choice can fail), then undoes the conditioning. H^-1 is composed from the inverse of
    the well-conditioned H' (pixel-space H is badly scaled, which costs accuracy in float32).
    """
    Tu, Tu_inv = _pixel_conditioner(u)
    Td, Td_inv = _direction_conditioner(d, w)
    un = u @ Tu.transpose(1, 2)
    dn = torch.nn.functional.normalize(d @ Td.transpose(1, 2), dim=-1)
    A = _skew(dn)[..., :, :, None] * un[..., None, None, :]  # kron([d]_x, u^T): (N, P, 3, 3, 3)
    A = (w.sqrt()[..., None, None, None] * A).reshape(u.shape[0], -1, 9)
    _, sv, Vh = torch.linalg.svd(A, full_matrices=False)
    bad = sv[:, -2] <= _eps(d) ** 0.5 * sv[:, 0]
    if bool(bad.any()):
        idx = torch.nonzero(bad).flatten().tolist()
        raise ValueError(f"homography DLT is rank-deficient for camera(s) {idx} (degenerate directions)")
    Hn = Vh[:, -1, :].reshape(-1, 3, 3)
    svh = torch.linalg.svdvals(Hn)
    bad = svh[:, 2] <= 10 * _eps(d) * svh[:, 0]
    if bool(bad.any()):
        idx = torch.nonzero(bad).flatten().tolist()
        raise ValueError(f"fitted homography is singular for camera(s) {idx} (directions in a plane?)")
    H = Td_inv @ Hn @ Tu
    H_inv = Tu_inv @ torch.linalg.inv(Hn) @ Td
    return H / H.norm(dim=(-2, -1), keepdim=True), H_inv / H_inv.norm(dim=(-2, -1), keepdim=True)


def _rq3(M: Tensor) -> tuple[Tensor, Tensor]:
    """RQ decomposition M = U Q (U upper-triangular, Q orthonormal) of (N, 3, 3), through QR."""
    P = torch.eye(3, dtype=M.dtype, device=M.device).flip(0)
    q, r = torch.linalg.qr((P @ M).transpose(-2, -1))
    return P @ r.transpose(-2, -1) @ P, P @ q.transpose(-2, -1)


def _camera_from_homography(M: Tensor, zero_skew: bool = True) -> tuple[Tensor, Tensor]:
    """World-to-camera rotation R and K from M = H^-1 ~ K R (H ~ R^T K^-1) by RQ decomposition.

    Signs: H is only known up to scale (of either sign), so M is negated if its determinant is
    negative; then diag(K) > 0 forces det R = +1. K is scaled so K[2, 2] = 1. With zero_skew the
    skew K[0, 1] is set to 0 and R, fx, fy, cx, cy are kept as decomposed (for clean rays the skew
    is ~0 already; no refit under the zero-skew constraint is done).
    """
    M = torch.where((torch.linalg.det(M) < 0)[:, None, None], -M, M)
    K, R = _rq3(M)
    sign = torch.sign(torch.diagonal(K, dim1=-2, dim2=-1))
    sign = torch.where(sign == 0, torch.ones_like(sign), sign)
    K = K * sign[:, None, :]
    R = R * sign[:, :, None]
    K = torch.triu(K / K[:, 2:3, 2:3])
    if zero_skew:
        K = K.clone()
        K[:, 0, 1] = 0
    return R, K


def _homogeneous_cells(crop_boxes: Tensor, grid: int) -> Tensor:
    xy = cell_centers(crop_boxes, grid)
    return torch.cat([xy, torch.ones_like(xy[..., :1])], dim=-1)


# ----------------------------------------------------------------------------------------------
# rays -> cameras


def rays_to_cameras(
    rays: Tensor, crop_boxes: Tensor, grid: int = 16, *, zero_skew: bool = True
) -> tuple[Tensor, Tensor, Tensor]:
    """Rays (N, grid*grid, 6) -> world-to-camera (X_cam = R X + t, OpenCV) R (N,3,3), t (N,3), K (N,3,3).

    Centre: linear least squares argmin_p sum ||p x d - m||^2. Rotation and intrinsics: normalised DLT
    homography d ~ H [u, v, 1] between the cells' full-image pixel coordinates and the directions
    (H ~ R^T K^-1), then RQ of H^-1 with sign fixes (diag K > 0, det R = +1) and K[2, 2] = 1. The
    fitted skew is set to zero unless zero_skew=False. Directions need not be unit: each ray <d, m>
    is rescaled by 1/|d| (the same line). t = -R c.
    """
    d, m, crop_boxes = _split_rays(rays, crop_boxes, grid)
    w = torch.ones(d.shape[:2], dtype=d.dtype, device=d.device)
    c = _fit_centers(d, m, w)
    _, H_inv = _fit_homography(_homogeneous_cells(crop_boxes, grid), d, w)
    R, K = _camera_from_homography(H_inv, zero_skew)
    return R, -(R @ c[..., None])[..., 0], K


def _robust_weights(r: Tensor, valid: Tensor, floor: Tensor, loss: str, k: float) -> Tensor:
    """IRLS weights for residual norms r (N, P) with a per-camera MAD scale (rays with valid only)."""
    med = torch.nanmedian(torch.where(valid, r, torch.full_like(r, float("nan"))), dim=1).values
    scale = torch.maximum(1.4826 * med, floor)[:, None]
    z = r / (k * scale)
    if loss == "cauchy":
        return 1 / (1 + z * z)
    return torch.where(z <= 1, torch.ones_like(z), 1 / z.clamp_min(1))  # huber


def rays_to_cameras_robust(
    rays: Tensor,
    crop_boxes: Tensor,
    grid: int = 16,
    weights: Tensor | None = None,
    *,
    iters: int = 10,
    loss: Literal["cauchy", "huber"] = "cauchy",
    tuning: float | None = None,
    zero_skew: bool = True,
) -> tuple[Tensor, Tensor, Tensor]:
    """Noisy rays -> world-to-camera (X_cam = R X + t, OpenCV) R, t, K, by IRLS.

    Method: start from the plain least-squares fit, then `iters` rounds of iteratively reweighted least
    squares on both fits independently: the centre fit with residual |c x d - m| (the distance from c
    to the ray's line) and the homography fit with residual |d - normalize(+-H u)| (chord of the angle
    between the ray and the current camera's ray; a reversed ray counts as wrong). Each residual is
    scaled by its camera's MAD (1.4826 * median), and weighted by the Cauchy (default, tuning 2.385)
    or Huber (tuning 1.345) function; `weights` (N, P) >= 0 multiply these (0 removes a ray).

    Why IRLS, not RANSAC: predicted rays carry dense noise plus some gross outliers (symmetric or
    confused patches), and every cell has a ray. IRLS uses all of them, costs a fixed number of
    batched linear solves (GPU friendly, no per-camera hypothesis loops), is deterministic, and the
    redescending Cauchy weights reject ~20-30% outliers from the least-squares start. RANSAC would
    need minimal 4-ray homographies, random sampling and still a final refit on inliers.
    """
    if loss not in ("cauchy", "huber"):
        raise ValueError(f"loss must be 'cauchy' or 'huber', got {loss!r}")
    if iters < 0:
        raise ValueError(f"iters must be >= 0, got {iters}")
    k = tuning if tuning is not None else (2.385 if loss == "cauchy" else 1.345)
    d, m, crop_boxes = _split_rays(rays, crop_boxes, grid)
    w0 = _check_weights(weights, d)
    valid = w0 > 0
    u = _homogeneous_cells(crop_boxes, grid)
    eps = _eps(d)
    c = _fit_centers(d, m, w0)
    H, H_inv = _fit_homography(u, d, w0)
    spread = (m.norm(dim=-1) * w0).sum(1) / w0.sum(1)  # ~ distance of the camera from the origin
    for _ in range(iters):
        r_c = (torch.linalg.cross(c[:, None, :].expand_as(d), d, dim=-1) - m).norm(dim=-1)
        hu = u @ H.transpose(1, 2)
        sign = torch.sign((w0 * (hu * d).sum(-1)).sum(1))
        sign = torch.where(sign == 0, torch.ones_like(sign), sign)
        r_h = (d - torch.nn.functional.normalize(sign[:, None, None] * hu, dim=-1)).norm(dim=-1)
        w_c = w0 * _robust_weights(r_c, valid, eps * (1 + c.norm(dim=-1) + spread), loss, k)
        w_h = w0 * _robust_weights(r_h, valid, torch.full_like(spread, eps), loss, k)
        c = _fit_centers(d, m, w_c)
        H, H_inv = _fit_homography(u, d, w_h)
    R, K = _camera_from_homography(H_inv, zero_skew)
    return R, -(R @ c[..., None])[..., 0], K


def _procrustes(d: Tensor, a: Tensor, w: Tensor) -> Tensor:
    """Weighted Kabsch: the rotation Q (..., 3, 3), det +1, minimising sum_p w_p |d_p - Q a_p|^2."""
    U, _, Vh = torch.linalg.svd(torch.einsum("...p,...pi,...pj->...ij", w, d, a))
    D = torch.ones(U.shape[:-1], dtype=U.dtype, device=U.device)
    D[..., 2] = torch.sign(torch.linalg.det(U @ Vh))
    return U @ (D[..., :, None] * Vh)


def rays_to_cameras_centred(
    rays: Tensor,
    crop_boxes: Tensor,
    image_sizes: Tensor,
    grid: int = 16,
    weights: Tensor | None = None,
    *,
    iters: int = 3,
    focal_range: tuple[float, float] = (0.2, 8.0),
) -> tuple[Tensor, Tensor, Tensor]:
    """Rays -> world-to-camera (X_cam = R X + t, OpenCV) R, t and pinhole K with the principal point at
    the image centre (W/2, H/2 in pixels, ``image_sizes`` (N, 2) as (W, H)), square pixels, no skew.

    Why: on the small crops the model sees, a free 3x3 homography (``rays_to_cameras``) trades rotation
    against principal point and focal length, so ray noise of 0.05 (about 3 deg per ray) turns into
    ~20 deg of rotation error; with the principal point fixed it stays ~1.5 deg (``tests/test_geometry``).
    The focal length of each image is found by a coarse-to-fine search over f / max(W, H) in
    ``focal_range`` (log-spaced), each candidate's rotation by weighted Procrustes between the predicted
    directions and normalize(K^-1 u); ``iters`` IRLS rounds (Cauchy, per-camera MAD scale) then
    down-weight outlier rays in both the rotation and the centre fit. ``weights`` (N, P) >= 0 multiply
    these. The centre is the least-squares point of the rays, t = -R c.
    """
    d, m, crop_boxes = _split_rays(rays, crop_boxes, grid)
    n = d.shape[0]
    _require_shape("image_sizes", image_sizes, (n, 2))
    if not 0 < focal_range[0] < focal_range[1]:
        raise ValueError(f"focal_range must be 0 < lo < hi, got {focal_range}")
    w0 = _check_weights(weights, d)
    valid = w0 > 0
    size = image_sizes.to(d)
    u = _homogeneous_cells(crop_boxes, grid)
    xy = u[..., :2] - size[:, None, :] / 2
    longest = size.amax(dim=1)
    eps = _eps(d)

    def fit(scales: Tensor, w: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        f = scales * longest[:, None]  # (N, F)
        a = torch.cat([xy[:, None] / f[..., None, None], torch.ones_like(xy[:, None, :, :1]).expand(
            -1, f.shape[1], -1, -1)], dim=-1)
        a = torch.nn.functional.normalize(a, dim=-1)
        Q = _procrustes(d[:, None].expand(-1, f.shape[1], -1, -1), a, w[:, None].expand(-1, f.shape[1], -1))
        r = (d[:, None] - a @ Q.transpose(-1, -2)).norm(dim=-1)  # (N, F, P)
        return f, Q, r

    w_h, w_c = w0, w0
    lo, hi = math.log(focal_range[0]), math.log(focal_range[1])
    for _ in range(iters + 1):
        scales = torch.exp(torch.linspace(lo, hi, 48, dtype=d.dtype, device=d.device)).expand(n, -1)
        for _ in range(6):  # coarse to fine: 48 candidates, then 17 around the best (8x finer), 5 times
            _, _, r = fit(scales, w_h)
            best = scales[torch.arange(n), ((r**2) * w_h[:, None]).sum(-1).argmin(dim=1)]
            step = (scales[:, 1] / scales[:, 0]).log()
            scales = best[:, None] * torch.exp(torch.linspace(-1, 1, 17, dtype=d.dtype, device=d.device)
                                               * step[:, None])
        f, Q, r = fit(best[:, None], w_h)
        c = _fit_centers(d, m, w_c)
        r_c = (torch.linalg.cross(c[:, None, :].expand_as(d), d, dim=-1) - m).norm(dim=-1)
        w_h = w0 * _robust_weights(r[:, 0], valid, torch.full_like(longest, eps), "cauchy", 2.385)
        w_c = w0 * _robust_weights(r_c, valid, eps * (1 + c.norm(dim=-1)), "cauchy", 2.385)
    R = Q[:, 0].transpose(1, 2)
    K = torch.zeros(n, 3, 3, dtype=d.dtype, device=d.device)
    K[:, 0, 0] = K[:, 1, 1] = f[:, 0]
    K[:, :2, 2] = size / 2
    K[:, 2, 2] = 1
    return R, -(R @ c[..., None])[..., 0], K


def rays_to_cameras_fixed_K(
    rays: Tensor, K: Tensor, crop_boxes: Tensor, grid: int = 16
) -> tuple[Tensor, Tensor]:
    """Rays and known K -> world-to-camera (X_cam = R X + t, OpenCV) R (N, 3, 3), t (N, 3).

    Centre by least squares as in rays_to_cameras; rotation by Kabsch/Procrustes between the
    camera-frame directions normalize(K^-1 u) and the predicted world directions (det R = +1).
    """
    d, m, crop_boxes = _split_rays(rays, crop_boxes, grid)
    _check_K(K, d.shape[0])
    K = K.to(d)
    w = torch.ones(d.shape[:2], dtype=d.dtype, device=d.device)
    c = _fit_centers(d, m, w)
    a = torch.linalg.solve(K, _homogeneous_cells(crop_boxes, grid).transpose(1, 2)).transpose(1, 2)
    a = torch.nn.functional.normalize(a, dim=-1)
    C = torch.einsum("npi,npj->nij", d, a)  # sum d a^T; want R^T a ~ d
    U, sv, Vh = torch.linalg.svd(C)
    if bool((sv[:, 1] <= 100 * _eps(d) * sv[:, 0]).any()):
        raise ValueError("ray directions are (nearly) parallel: the rotation fit is rank-deficient")
    D = torch.ones_like(sv)
    D[:, 2] = torch.sign(torch.linalg.det(U @ Vh))
    Rt = U @ (D[:, :, None] * Vh)  # camera-to-world rotation
    R = Rt.transpose(1, 2)
    return R, -(R @ c[..., None])[..., 0]


# ----------------------------------------------------------------------------------------------
# scene normalisation


@dataclass(frozen=True)
class SceneSimilarity:
    """World similarity X_new = scale * (rotation @ X_old + translation); scale (), rotation (3, 3)."""

    scale: Tensor
    rotation: Tensor
    translation: Tensor

    def apply(self, points: Tensor) -> Tensor:
        """Map world points (..., 3) from the old to the new world frame."""
        return self.scale * (points @ self.rotation.T + self.translation)

    def invert(self, points: Tensor) -> Tensor:
        """Map world points (..., 3) from the new back to the old world frame."""
        return (points / self.scale - self.translation) @ self.rotation


def _apply_similarity(R: Tensor, t: Tensor, sim: SceneSimilarity) -> tuple[Tensor, Tensor]:
    """World-to-camera (X_cam = R X + t, OpenCV) poses re-expressed in the similarity's new world."""
    Rn = R @ sim.rotation.T
    tn = sim.scale * (t - (Rn @ sim.translation[:, None])[..., 0])
    return Rn, tn


def normalize_scene(
    R: Tensor, t: Tensor, *, parallel_tol: float | None = None
) -> tuple[Tensor, Tensor, SceneSimilarity]:
    """World-to-camera (X_cam = R X + t, OpenCV) poses of one scene -> the paper's normalised frame.

    New world: origin at the point closest (least squares) to all optical axes c_i + s R_i^T e_z,
    rotated so camera 0 has R = I, scaled so camera 0's |t| = 1. Returns (R_n, t_n, sim), sim the
    world similarity applied; denormalize_scene inverts it exactly.

    Degenerate case: where the axes are (nearly) parallel (N = 1, forward-facing rigs; eigenvalues of
    sum (I - a a^T) below parallel_tol times the largest, default max(1e-6, 1000 eps)) the origin is
    undetermined along those directions; there it is taken from the fallback point
    mean centre + L * mean axis, L = RMS distance of the centres from their mean (1 if they coincide),
    while the well-determined directions keep the least-squares solution. If the origin lands on
    camera 0's centre, the scale uses the mean centre distance instead (1 if that is zero too).
    """
    n = _check_pose(R, t)
    if n < 1:
        raise ValueError("need at least one camera")
    eps = _eps(R)
    tol = parallel_tol if parallel_tol is not None else max(1e-6, 1e3 * eps)
    c = camera_centers(R, t)
    a = torch.nn.functional.normalize(R[:, 2, :], dim=-1)  # optical axes in world: R^T e_z
    eye = torch.eye(3, dtype=R.dtype, device=R.device)
    P = eye - a[:, :, None] * a[:, None, :]
    A = P.sum(0)
    b = (P @ c[:, :, None]).sum(0)[:, 0]
    c_mean = c.mean(0)
    spread = (c - c_mean).norm(dim=-1).pow(2).mean().sqrt()
    scene = 1 + c_mean.norm()
    L = torch.where(spread > 1e3 * eps * scene, spread, torch.ones_like(spread))
    a_mean = a.mean(0)
    a_mean = torch.nn.functional.normalize(torch.where(a_mean.norm() > 0.5, a_mean, a[0]), dim=0)
    p0 = c_mean + L * a_mean
    ev, V = torch.linalg.eigh(A)
    inv = torch.where(ev > tol * ev[-1], 1 / ev, torch.zeros_like(ev))
    origin = p0 + V @ (inv * (V.T @ (b - A @ p0)))
    Q = R[0]
    dist0 = (c[0] - origin).norm()
    dist_mean = (c - origin).norm(dim=-1).mean()
    dist = torch.where(dist0 > 1e3 * eps * scene, dist0, dist_mean)
    dist = torch.where(dist > 1e3 * eps * scene, dist, torch.ones_like(dist))
    sim = SceneSimilarity(scale=1 / dist, rotation=Q.clone(), translation=-(Q @ origin))
    Rn, tn = _apply_similarity(R, t, sim)
    return Rn, tn, sim


def denormalize_scene(R_n: Tensor, t_n: Tensor, sim: SceneSimilarity) -> tuple[Tensor, Tensor]:
    """World-to-camera (X_cam = R X + t, OpenCV) poses in the normalised frame -> the original frame."""
    _check_pose(R_n, t_n)
    R = R_n @ sim.rotation
    t = t_n / sim.scale + (R_n @ sim.translation[:, None])[..., 0]
    return R, t
