"""Tests of rayinit.conventions: exact round trips and hand-checked cases pinning each convention."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from rayinit import conventions as C

TOL = 1e-12


def random_cameras(n: int, seed: int, square: bool = False):
    """World-to-camera OpenCV R, t; K in pixels (top-left pixel centre (0.5, 0.5)); sizes (W, H)."""
    rng = np.random.default_rng(seed)
    R = Rotation.random(n, random_state=seed).as_matrix()
    t = rng.normal(size=(n, 3)) * 3.0
    sizes = np.stack([rng.integers(100, 2000, n), rng.integers(100, 2000, n)], axis=1).astype(float)
    if square:
        sizes[:, 1] = sizes[:, 0]
    f = rng.uniform(0.5, 2.0, n) * sizes.max(axis=1)
    K = C.intrinsics_matrix(f, f * rng.uniform(0.9, 1.1, n), sizes[:, 0] * rng.uniform(0.4, 0.6, n),
                            sizes[:, 1] * rng.uniform(0.4, 0.6, n))
    return R, t, K, sizes


def project(K, R, t, X):
    """Pixels (N, M, 2) of world points X (M, 3) under world-to-camera OpenCV (K, R, t)."""
    x = np.einsum("nij,mj->nmi", R, X) + t[:, None]
    uv = np.einsum("nij,nmj->nmi", K, x)
    return uv[..., :2] / uv[..., 2:]


def test_centers_round_trip():
    R, t, _, _ = random_cameras(20, 0)
    c = C.camera_centers(R, t)
    assert np.allclose(C.world_to_camera_from_centers(R, c), t, atol=TOL)
    assert np.allclose(np.einsum("nij,nj->ni", R, c) + t, 0, atol=TOL)  # the centre maps to the camera origin


def test_camera_centers_numpy_and_torch_agree_with_the_former_definitions():
    """One definition for numpy and torch: equal bit for bit to the former numpy and torch einsums."""
    import torch

    R, t, _, _ = random_cameras(200, 3)
    R, t = R * np.geomspace(1e-3, 1e3, 200)[:, None, None], t * 100.0
    c = C.camera_centers(R, t)
    assert c.dtype == np.float64 and np.array_equal(c, -np.einsum("nji,nj->ni", R, t))
    for dtype in (torch.float64, torch.float32):
        Rt, tt = torch.as_tensor(R, dtype=dtype), torch.as_tensor(t, dtype=dtype)
        ct = C.camera_centers(Rt, tt)
        assert isinstance(ct, torch.Tensor) and ct.dtype == dtype
        assert torch.equal(ct, -torch.einsum("nji,nj->ni", Rt, tt))
    assert np.array_equal(C.camera_centers(R[0], t[0]), c[:1])  # one unbatched camera
    assert C.camera_centers(torch.as_tensor(R[0]), torch.as_tensor(t[0])).shape == (1, 3)
    with pytest.raises(ValueError, match="camera_centers needs"):
        C.camera_centers(R, np.zeros((200, 4)))


def test_homogeneous():
    R, t, _, _ = random_cameras(5, 1)
    M = C.to_homogeneous(R, t)
    assert np.allclose(M[:, :3, :3], R) and np.allclose(M[:, :3, 3], t) and np.allclose(M[:, 3], [0, 0, 0, 1])


def test_opengl_round_trip():
    R, t, _, _ = random_cameras(50, 2)
    c2w = C.to_opengl_c2w(R, t)
    R2, t2 = C.from_opengl_c2w(c2w)
    assert np.allclose(R2, R, atol=TOL) and np.allclose(t2, t, atol=TOL)
    R3, t3 = C.from_opengl_c2w(c2w[:, :3])  # 3x4 accepted
    assert np.allclose(R3, R, atol=TOL) and np.allclose(t3, t, atol=TOL)
    assert np.allclose(C.to_opengl_c2w(R2, t2), c2w, atol=TOL)


def test_opengl_hand_checked():
    # OpenCV camera at the origin looking down +z: OpenGL camera +z (back) points to world -z
    c2w = C.to_opengl_c2w(np.eye(3), np.zeros(3))[0]
    assert np.allclose(c2w, np.diag([1.0, -1.0, -1.0, 1.0]))
    assert np.allclose(c2w[:3, 2], [0, 0, -1]) and np.allclose(c2w[:3, 1], [0, -1, 0])
    # camera at (0, 0, -5) looking at the origin (+z): t = (0, 0, 5); the centre is c2w's last column
    c2w = C.to_opengl_c2w(np.eye(3), np.array([0.0, 0.0, 5.0]))[0]
    assert np.allclose(c2w[:3, 3], [0, 0, -5])
    # an OpenGL camera looking down -z from (0, 0, 5) (the nerfstudio default) sees the origin in front
    gl = np.eye(4)
    gl[2, 3] = 5.0
    R, t = C.from_opengl_c2w(gl)
    assert np.allclose((R[0] @ np.zeros(3) + t[0]), [0, 0, 5])  # depth +5 in OpenCV camera coordinates
    assert np.allclose(R[0] @ [0, 1, 0], [0, -1, 0])  # world up is image up (OpenCV y down)


def test_opengl_rejects_bad_input():
    with pytest.raises(ValueError):
        C.from_opengl_c2w(np.eye(3))
    bad = np.eye(4)
    bad[0, 0] = np.nan
    with pytest.raises(ValueError):
        C.from_opengl_c2w(bad)


def test_colmap_round_trip_and_hand_checked():
    R, t, _, _ = random_cameras(50, 3)
    q, tv = C.to_colmap(R, t)
    assert np.all(q[:, 0] >= 0) and np.allclose(np.linalg.norm(q, axis=1), 1)
    R2, t2 = C.from_colmap(q, tv)
    assert np.allclose(R2, R, atol=TOL) and np.allclose(t2, t, atol=TOL)
    assert np.allclose(C.qvec_to_rotmat(C.rotmat_to_qvec(R)), R, atol=TOL)
    assert np.allclose(C.qvec_to_rotmat(-3.0 * q), R, atol=TOL)  # any non-zero norm and sign
    # 90 deg about z: qvec (w, x, y, z) = (cos 45, 0, 0, sin 45)
    Rz = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    assert np.allclose(C.rotmat_to_qvec(Rz)[0], [np.sqrt(0.5), 0, 0, np.sqrt(0.5)])
    assert np.allclose(C.rotmat_to_qvec(np.eye(3))[0], [1, 0, 0, 0])
    with pytest.raises(ValueError):
        C.qvec_to_rotmat(np.zeros(4))


def test_pytorch3d_round_trip():
    R, t, K, sizes = random_cameras(50, 4)
    Rp, Tp, f, p = C.to_pytorch3d(R, t, K, sizes)
    R2, t2, K2 = C.from_pytorch3d(Rp, Tp, f, p, sizes)
    assert np.allclose(R2, R, atol=TOL) and np.allclose(t2, t, atol=TOL)
    assert np.allclose(K2, K, atol=1e-9)


def test_pytorch3d_hand_checked_non_square():
    W, H = 640.0, 480.0
    K = C.intrinsics_matrix(500.0, 520.0, 300.0, 250.0)
    Rp, Tp, f, p = C.to_pytorch3d(np.eye(3), np.zeros(3), K, np.array([W, H]))
    s2 = min(W, H) / 2  # 240
    assert np.allclose(f[0], [500 / s2, 520 / s2])
    assert np.allclose(p[0], [(320 - 300) / s2, (240 - 250) / s2])  # +x left, +y up in NDC
    assert np.allclose(Rp[0], np.diag([-1.0, -1.0, 1.0]))
    # projection in PyTorch3D's own formulas equals the OpenCV pixel projection
    rng = np.random.default_rng(5)
    R, t, K, sizes = random_cameras(10, 5)
    Rp, Tp, f, p = C.to_pytorch3d(R, t, K, sizes)
    X = rng.normal(size=(30, 3))
    uv = project(K, R, t, X)
    Xv = np.einsum("mj,nji->nmi", X, Rp) + Tp[:, None]  # row vectors: X @ R + T
    ndc = f[:, None] * Xv[..., :2] / Xv[..., 2:] + p[:, None]
    half = sizes.min(axis=1)[:, None, None] / 2
    uv_p3d = sizes[:, None] / 2 - ndc * half
    front = (np.einsum("nij,mj->nmi", R, X) + t[:, None])[..., 2] > 0.1
    assert np.allclose(uv_p3d[front], uv[front], atol=1e-8)


def test_llff_round_trip_and_columns():
    R, t, _, sizes = random_cameras(30, 6)
    f = sizes.max(axis=1) * 0.9
    K = C.intrinsics_matrix(f, f, sizes[:, 0] / 2, sizes[:, 1] / 2)
    bounds = np.stack([np.full(30, 0.5), np.full(30, 9.0)], axis=1)
    rows = C.to_llff(R, t, K, sizes, bounds)
    assert rows.shape == (30, 17)
    R2, t2, K2, wh, b2 = C.from_llff(rows)
    assert np.allclose(R2, R, atol=TOL) and np.allclose(t2, t, atol=TOL) and np.allclose(K2, K, atol=1e-9)
    assert np.allclose(wh, sizes) and np.allclose(b2, bounds)
    # hand-checked: an identity OpenCV camera has LLFF columns (down, right, back) = (+y, +x, -z)
    row = C.to_llff(np.eye(3), [0, 0, 0], C.intrinsics_matrix(400, 400, 320, 240), [[640, 480]], [[1, 2]])[0]
    mats = row[:15].reshape(3, 5)
    assert np.allclose(mats[:, 0], [0, 1, 0]) and np.allclose(mats[:, 1], [1, 0, 0])
    assert np.allclose(mats[:, 2], [0, 0, -1]) and np.allclose(mats[:, 4], [480, 640, 400])
    # a downscaled image folder scales the focal length
    _, _, K4, wh4, _ = C.from_llff(row[None], np.array([[160.0, 120.0]]))
    assert np.allclose(K4[0], C.intrinsics_matrix(100, 100, 80, 60)[0]) and np.allclose(wh4, [[160, 120]])
    with pytest.raises(ValueError):
        C.to_llff(R, t, C.intrinsics_matrix(f, f * 1.1, sizes[:, 0] / 2, sizes[:, 1] / 2), sizes, bounds)
    with pytest.raises(ValueError):
        C.from_llff(rows[:, :15])


def test_nearest_rotation():
    R, _, _, _ = random_cameras(10, 7)
    noisy = R + 1e-4 * np.random.default_rng(7).normal(size=R.shape)
    Rn = C.nearest_rotation(noisy)
    assert np.allclose(np.einsum("nji,njk->nik", Rn, Rn), np.eye(3), atol=TOL)
    assert np.allclose(np.linalg.det(Rn), 1) and np.abs(Rn - R).max() < 1e-3
    assert np.allclose(C.nearest_rotation(R), R, atol=TOL)


def test_apply_similarity_keeps_relative_poses_and_projections():
    R, t, K, _ = random_cameras(8, 8)
    s, Q, u = 2.5, Rotation.random(random_state=9).as_matrix(), np.array([1.0, -2.0, 0.5])
    R2, t2 = C.apply_similarity(R, t, s, Q, u)
    rel = np.einsum("nij,mkj->nmik", R, R)  # R_n R_m^T
    rel2 = np.einsum("nij,mkj->nmik", R2, R2)
    assert np.allclose(rel, rel2, atol=TOL)
    assert np.allclose(C.camera_centers(R2, t2), s * C.camera_centers(R, t) @ Q.T + u, atol=1e-10)
    X = np.random.default_rng(10).normal(size=(20, 3))
    assert np.allclose(project(K, R, t, X), project(K, R2, t2, s * X @ Q.T + u), atol=1e-6)
