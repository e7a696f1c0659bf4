"""Tests of rayinit.geometry: conventions, exact round trips, robustness, normalisation, errors."""

from __future__ import annotations

import math

import pytest
import torch

from rayinit.conventions import camera_centers
from rayinit.geometry import (
    SceneSimilarity,
    cameras_to_rays,
    cell_centers,
    denormalize_scene,
    ndc_coordinates,
    normalize_scene,
    rays_to_cameras,
    rays_to_cameras_centred,
    rays_to_cameras_fixed_K,
    rays_to_cameras_robust,
)

F64 = torch.float64
F32 = torch.float32


# ----------------------------------------------------------------------------------------------
# helpers


def random_rotations(n: int, gen: torch.Generator) -> torch.Tensor:
    q, r = torch.linalg.qr(torch.randn(n, 3, 3, generator=gen, dtype=F64))
    q = q * torch.sign(torch.diagonal(r, dim1=-2, dim2=-1))[:, None, :]
    return torch.where((torch.linalg.det(q) < 0)[:, None, None], -q, q)


def random_cameras(n: int, seed: int, square: bool = False) -> tuple[torch.Tensor, ...]:
    """Random world-to-camera R, t, K (fx != fy, off-centre principal point), off-centre crop boxes
    partially outside a 640 x 480 image, focal 0.5x-3x the crop size; float64."""
    gen = torch.Generator().manual_seed(seed)

    def uni(lo: float, hi: float) -> torch.Tensor:
        return lo + (hi - lo) * torch.rand(n, generator=gen, dtype=F64)

    W, H = 640.0, 480.0
    R = random_rotations(n, gen)
    c = 3 * torch.randn(n, 3, generator=gen, dtype=F64)
    t = -(R @ c[..., None])[..., 0]
    w = uni(80, 300)
    h = w if square else w * uni(0.7, 1.4)
    fx = w * uni(0.5, 3.0)
    fy = fx * uni(0.8, 1.25)
    K = torch.zeros(n, 3, 3, dtype=F64)
    K[:, 0, 0], K[:, 1, 1] = fx, fy
    K[:, 0, 2], K[:, 1, 2] = W / 2 + uni(-0.2, 0.2) * W, H / 2 + uni(-0.2, 0.2) * H
    K[:, 2, 2] = 1
    x0, y0 = uni(-0.2 * W, 0.9 * W), uni(-0.2 * H, 0.9 * H)
    boxes = torch.stack([x0, y0, x0 + w, y0 + h], dim=-1)
    return R, t, K, boxes


def look_at_scene(n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Cameras on a sphere of radius ~3 looking near the origin; world-to-camera R, t (float64)."""
    gen = torch.Generator().manual_seed(seed)
    c = 3 * torch.nn.functional.normalize(torch.randn(n, 3, generator=gen, dtype=F64), dim=-1)
    z = torch.nn.functional.normalize(0.2 * torch.randn(n, 3, generator=gen, dtype=F64) - c, dim=-1)
    up = torch.randn(n, 3, generator=gen, dtype=F64)
    x = torch.nn.functional.normalize(torch.linalg.cross(up, z), dim=-1)
    y = torch.linalg.cross(z, x)
    R = torch.stack([x, y, z], dim=1)
    return R, -(R @ c[..., None])[..., 0]


def rotation_error_deg(A: torch.Tensor, B: torch.Tensor) -> torch.Tensor:
    """Angle of A B^T in degrees, accurate for tiny angles (2 asin(|A B^T - I|_F / sqrt 8))."""
    M = A.double() @ B.double().transpose(-2, -1) - torch.eye(3, dtype=F64)
    return torch.rad2deg(2 * torch.asin((torch.linalg.matrix_norm(M) / math.sqrt(8)).clamp(max=1)))


def with_outliers(rays: torch.Tensor, frac: float, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Replace a fraction of rays with random lines through random points; return rays and mask."""
    gen = torch.Generator().manual_seed(seed)
    mask = torch.rand(rays.shape[:2], generator=gen) < frac
    d = torch.randn(*rays.shape[:2], 3, generator=gen, dtype=rays.dtype)
    d = torch.nn.functional.normalize(d, dim=-1)
    p = 2 * torch.randn(*rays.shape[:2], 3, generator=gen, dtype=rays.dtype)
    bad = torch.cat([d, torch.linalg.cross(p, d)], dim=-1)
    return torch.where(mask[..., None], bad, rays), mask


def assert_cameras_close(R, t, K, R2, t2, K2, rot_deg, rel, pp_px):
    c, c2 = camera_centers(R, t).double(), camera_centers(R2, t2).double()
    assert rotation_error_deg(R2, R).max() < rot_deg
    assert ((c2 - c).norm(dim=-1) / (1 + c.norm(dim=-1))).max() < rel
    if K is not None:
        for i in (0, 1):
            assert ((K2[:, i, i].double() - K[:, i, i].double()) / K[:, i, i].double()).abs().max() < rel
        assert (K2[:, :2, 2].double() - K[:, :2, 2].double()).abs().max() < pp_px


# ----------------------------------------------------------------------------------------------
# conventions


def test_cell_centers_layout_non_square_box():
    boxes = torch.tensor([[10.0, 20.0, 30.0, 60.0]], dtype=F64)
    got = cell_centers(boxes, grid=2)
    want = torch.tensor([[[15.0, 30.0], [25.0, 30.0], [15.0, 50.0], [25.0, 50.0]]], dtype=F64)
    torch.testing.assert_close(got, want)


def test_ndc_coordinates_by_hand_non_square_image():
    sizes = torch.tensor([[200.0, 100.0]], dtype=F64)  # W = 200, H = 100, s = 100
    boxes = torch.tensor([[0.0, 0.0, 40.0, 40.0]], dtype=F64)  # centres x, y in {10, 30}
    got = ndc_coordinates(boxes, sizes, grid=2)
    # x_ndc = (100 - x) / 50, y_ndc = (50 - y) / 50: +X left, +Y up.
    want = torch.tensor([[[1.8, 0.8], [1.4, 0.8], [1.8, 0.4], [1.4, 0.4]]], dtype=F64)
    torch.testing.assert_close(got, want)


def test_ndc_full_square_crop_matches_reference_patch_grid():
    sizes = torch.tensor([[224.0, 224.0]])
    got = ndc_coordinates(torch.tensor([[0.0, 0.0, 224.0, 224.0]]), sizes, grid=16)
    torch.testing.assert_close(got[0, 0], torch.tensor([1 - 1 / 16, 1 - 1 / 16]))
    torch.testing.assert_close(got[0, 1], torch.tensor([1 - 3 / 16, 1 - 1 / 16]))  # next along x
    torch.testing.assert_close(got[0, -1], torch.tensor([-1 + 1 / 16, -1 + 1 / 16]))


def test_hand_computed_ray_pins_convention():
    # f = 1 px, principal point (1, 1), crop [0, 0, 2, 2], grid 2, R = I, centre (0, 0, 2).
    R = torch.eye(3, dtype=F64)[None]
    t = torch.tensor([[0.0, 0.0, -2.0]], dtype=F64)
    K = torch.tensor([[[1.0, 0.0, 1.0], [0.0, 1.0, 1.0], [0.0, 0.0, 1.0]]], dtype=F64)
    boxes = torch.tensor([[0.0, 0.0, 2.0, 2.0]], dtype=F64)
    rays = cameras_to_rays(R, t, K, boxes, grid=2)
    s = math.sqrt(1.5)
    # top-left cell (0.5, 0.5): K^-1 u = (-0.5, -0.5, 1) -> -x (left), -y (up), forward.
    torch.testing.assert_close(rays[0, 0, :3], torch.tensor([-0.5, -0.5, 1.0], dtype=F64) / s)
    torch.testing.assert_close(rays[0, 0, 3:], torch.tensor([1.0, -1.0, 0.0], dtype=F64) / s)  # c x d
    torch.testing.assert_close(rays[0, 3, :3], torch.tensor([0.5, 0.5, 1.0], dtype=F64) / s)  # bottom-right
    torch.testing.assert_close(camera_centers(R, t), torch.tensor([[0.0, 0.0, 2.0]], dtype=F64))


def test_moments_perpendicular_and_point_independent():
    R, t, K, boxes = random_cameras(6, seed=1)
    rays = cameras_to_rays(R, t, K, boxes)
    d, m = rays[..., :3], rays[..., 3:]
    torch.testing.assert_close(d.norm(dim=-1), torch.ones(d.shape[:2], dtype=F64))
    assert (d * m).sum(-1).abs().max() < 1e-12
    s = 10 * torch.randn(d.shape[:2], generator=torch.Generator().manual_seed(2), dtype=F64)[..., None]
    p = camera_centers(R, t)[:, None, :] + s * d  # other points on each ray
    torch.testing.assert_close(torch.linalg.cross(p, d), m, atol=1e-11, rtol=0)


# ----------------------------------------------------------------------------------------------
# exact round trips


def test_round_trip_float64():
    R, t, K, boxes = random_cameras(64, seed=3)
    R2, t2, K2 = rays_to_cameras(cameras_to_rays(R, t, K, boxes), boxes)
    assert_cameras_close(R, t, K, R2, t2, K2, rot_deg=1e-4, rel=1e-6, pp_px=1e-6)
    torch.testing.assert_close(torch.linalg.det(R2), torch.ones(64, dtype=F64))
    assert (K2[:, 0, 1] == 0).all() and (K2[:, 1:, 0] == 0).all() and (K2[:, 2, 2] == 1).all()


def test_round_trip_keeps_skew_when_asked():
    R, t, K, boxes = random_cameras(8, seed=4)
    K = K.clone()
    K[:, 0, 1] = 0.05 * K[:, 0, 0]
    R2, t2, K2 = rays_to_cameras(cameras_to_rays(R, t, K, boxes), boxes, zero_skew=False)
    torch.testing.assert_close(K2, K, atol=1e-6, rtol=1e-9)
    assert rotation_error_deg(R2, R).max() < 1e-4


def test_round_trip_float32():
    R, t, K, boxes = (x.float() for x in random_cameras(64, seed=5))
    R2, t2, K2 = rays_to_cameras(cameras_to_rays(R, t, K, boxes), boxes)
    assert R2.dtype == t2.dtype == K2.dtype == F32
    # float32 tolerances: 0.01 deg, 1e-4 relative (centre error over 1 + |c|), 0.05 px.
    assert_cameras_close(R, t, K, R2, t2, K2, rot_deg=1e-2, rel=1e-4, pp_px=5e-2)


def test_round_trip_square_crops_other_grid():
    R, t, K, boxes = random_cameras(16, seed=6, square=True)
    R2, t2, K2 = rays_to_cameras(cameras_to_rays(R, t, K, boxes, grid=8), boxes, grid=8)
    assert_cameras_close(R, t, K, R2, t2, K2, rot_deg=1e-4, rel=1e-6, pp_px=1e-6)


def test_non_unit_rays_are_the_same_lines():
    R, t, K, boxes = random_cameras(8, seed=7)
    rays = cameras_to_rays(R, t, K, boxes)
    scale = 0.1 + 5 * torch.rand(rays.shape[:2], generator=torch.Generator().manual_seed(8), dtype=F64)
    sign = torch.where(torch.arange(rays.shape[1]) % 3 == 0, -1.0, 1.0).to(F64)  # some reversed
    R2, t2, K2 = rays_to_cameras(rays * (scale * sign)[..., None], boxes)
    assert_cameras_close(R, t, K, R2, t2, K2, rot_deg=1e-4, rel=1e-6, pp_px=1e-6)


@pytest.mark.parametrize("dtype, rot_deg, rel", [(F64, 1e-4, 1e-6), (F32, 1e-2, 1e-4)])
def test_fixed_K_exact(dtype, rot_deg, rel):
    R, t, K, boxes = (x.to(dtype) for x in random_cameras(32, seed=9))
    R2, t2 = rays_to_cameras_fixed_K(cameras_to_rays(R, t, K, boxes), K, boxes)
    assert R2.dtype == dtype
    assert_cameras_close(R, t, None, R2, t2, None, rot_deg=rot_deg, rel=rel, pp_px=0)
    torch.testing.assert_close(torch.linalg.det(R2), torch.ones(32, dtype=dtype))


@pytest.mark.parametrize("dtype, rot_deg, rel, pp", [(F64, 1e-4, 1e-6, 1e-6), (F32, 1e-2, 1e-4, 5e-2)])
def test_robust_exact_on_clean_rays(dtype, rot_deg, rel, pp):
    R, t, K, boxes = (x.to(dtype) for x in random_cameras(32, seed=10))
    R2, t2, K2 = rays_to_cameras_robust(cameras_to_rays(R, t, K, boxes), boxes)
    assert_cameras_close(R, t, K, R2, t2, K2, rot_deg=rot_deg, rel=rel, pp_px=pp)


# ----------------------------------------------------------------------------------------------
# robustness


def _normalised_scene_rays(n: int, seed: int):
    R, t = look_at_scene(n, seed)
    R, t, _ = normalize_scene(R, t)
    gen = torch.Generator().manual_seed(seed + 1)
    f = 224 * (1 + torch.rand(n, generator=gen, dtype=F64))
    K = torch.zeros(n, 3, 3, dtype=F64)
    K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2], K[:, 2, 2] = f, 1.05 * f, 320, 240, 1
    boxes = torch.tensor([[208.0, 128.0, 432.0, 352.0]], dtype=F64).expand(n, 4).contiguous()
    return R, t, K, boxes, cameras_to_rays(R, t, K, boxes)


def test_robust_clearly_better_with_20pct_outliers():
    R, t, K, boxes, rays = _normalised_scene_rays(16, seed=11)
    noisy, _ = with_outliers(rays, 0.2, seed=12)
    noisy = noisy + 0.002 * torch.randn(noisy.shape, generator=torch.Generator().manual_seed(13), dtype=F64)
    c = camera_centers(R, t)
    errs = {}
    for name, fn in (("plain", rays_to_cameras), ("robust", rays_to_cameras_robust)):
        R2, t2, K2 = fn(noisy, boxes)
        errs[name] = (
            rotation_error_deg(R2, R).median().item(),
            (camera_centers(R2, t2) - c).norm(dim=-1).median().item(),
            ((K2[:, 0, 0] - K[:, 0, 0]) / K[:, 0, 0]).abs().median().item(),
        )
    (rp, cp, fp), (rr, cr, fr) = errs["plain"], errs["robust"]
    assert rr < 1.0 and cr < 0.01 and fr < 0.01, errs
    assert rr < 0.1 * rp and cr < 0.1 * cp and fr < 0.1 * fp, errs


def _centred(K: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """K with fy = fx (within the default focal_range) and the principal point at the centre of a
    640 x 480 image, and the sizes."""
    K = K.clone()
    K[:, 0, 0] = K[:, 0, 0].clamp(160, 4000)
    K[:, 1, 1], K[:, 0, 2], K[:, 1, 2] = K[:, 0, 0], 320, 240
    return K, torch.tensor([[640, 480]]).expand(K.shape[0], 2)


def test_centred_exact_on_clean_rays():
    R, t, K, boxes = random_cameras(32, seed=21)
    K, sizes = _centred(K)
    R2, t2, K2 = rays_to_cameras_centred(cameras_to_rays(R, t, K, boxes), boxes, sizes)
    assert_cameras_close(R, t, K, R2, t2, K2, rot_deg=1e-3, rel=1e-4, pp_px=1e-9)


def test_centred_much_less_sensitive_to_ray_noise_than_a_free_homography():
    """Ray noise of 0.05 on a sparse look-at scene: the free DLT + RQ trades rotation against the
    principal point (tens of degrees), the centred fit stays within a few degrees."""
    R, t, K, boxes, rays = _normalised_scene_rays(16, seed=22)
    K, sizes = _centred(K)
    rays = cameras_to_rays(R, t, K, boxes)
    noisy = rays + 0.05 * torch.randn(rays.shape, generator=torch.Generator().manual_seed(23), dtype=F64)
    free = rotation_error_deg(rays_to_cameras_robust(noisy, boxes)[0], R).median().item()
    centred = rotation_error_deg(rays_to_cameras_centred(noisy, boxes, sizes)[0], R).median().item()
    assert centred < 3.0 and centred < 0.25 * free, (centred, free)


def test_centred_rejects_bad_sizes_and_range():
    R, t, K, boxes = random_cameras(4, seed=24)
    rays = cameras_to_rays(R, t, K, boxes)
    with pytest.raises(ValueError, match="image_sizes"):
        rays_to_cameras_centred(rays, boxes, torch.tensor([[640, 480]]))
    with pytest.raises(ValueError, match="focal_range"):
        rays_to_cameras_centred(rays, boxes, torch.tensor([[640, 480]] * 4), focal_range=(2.0, 1.0))


def test_robust_zero_weights_remove_outliers_exactly():
    R, t, K, boxes, rays = _normalised_scene_rays(8, seed=14)
    noisy, mask = with_outliers(rays, 0.3, seed=15)
    R2, t2, K2 = rays_to_cameras_robust(noisy, boxes, weights=(~mask).to(F64), iters=0)
    assert_cameras_close(R, t, K, R2, t2, K2, rot_deg=1e-4, rel=1e-6, pp_px=1e-6)


def test_robust_huber_runs_and_is_exact_on_clean():
    R, t, K, boxes, rays = _normalised_scene_rays(4, seed=16)
    R2, t2, K2 = rays_to_cameras_robust(rays, boxes, loss="huber")
    assert_cameras_close(R, t, K, R2, t2, K2, rot_deg=1e-4, rel=1e-6, pp_px=1e-6)


# ----------------------------------------------------------------------------------------------
# scene normalisation


def _check_normalised(R, t, Rn, tn, sim):
    torch.testing.assert_close(Rn[0], torch.eye(3, dtype=R.dtype), atol=1e-12, rtol=0)
    torch.testing.assert_close(tn[0].norm(), torch.tensor(1.0, dtype=R.dtype))
    R2, t2 = denormalize_scene(Rn, tn, sim)
    torch.testing.assert_close(R2, R, atol=1e-12, rtol=0)
    torch.testing.assert_close(t2, t, atol=1e-11, rtol=0)
    # relative poses: rotation unchanged, relative translation scaled by sim.scale
    rel_R = R[:, None] @ R[None].transpose(-2, -1)  # R_i R_j^T
    torch.testing.assert_close(Rn[:, None] @ Rn[None].transpose(-2, -1), rel_R, atol=1e-12, rtol=0)
    rel_t = t[:, None] - (rel_R @ t[None, :, :, None])[..., 0]
    rel_tn = tn[:, None] - (rel_R @ tn[None, :, :, None])[..., 0]
    torch.testing.assert_close(rel_tn, sim.scale * rel_t, atol=1e-11, rtol=0)
    # camera-frame points only scale: X_cam_new = scale * X_cam_old
    X = torch.randn(5, 3, generator=torch.Generator().manual_seed(0), dtype=R.dtype)
    old = X @ R.transpose(1, 2) + t[:, None]
    new = sim.apply(X) @ Rn.transpose(1, 2) + tn[:, None]
    torch.testing.assert_close(new, sim.scale * old, atol=1e-11, rtol=0)
    torch.testing.assert_close(sim.invert(sim.apply(X)), X)


def test_normalize_scene_properties_and_origin():
    R, t = look_at_scene(7, seed=17)
    Rn, tn, sim = normalize_scene(R, t)
    assert isinstance(sim, SceneSimilarity)
    _check_normalised(R, t, Rn, tn, sim)
    # the new origin is the least-squares point of the optical axes: sum (I - a a^T)(0 - c) = 0
    c, a = camera_centers(Rn, tn), Rn[:, 2, :]
    P = torch.eye(3, dtype=F64) - a[:, :, None] * a[:, None, :]
    assert (P @ c[..., None]).sum(0).abs().max() < 1e-10


@pytest.mark.parametrize("case", ["single", "parallel_forward", "coincident"])
def test_normalize_scene_degenerate_is_finite(case):
    if case == "single":
        R, t = look_at_scene(1, seed=18)
    else:
        Rz = random_rotations(1, torch.Generator().manual_seed(19)).expand(5, 3, 3)
        roll = torch.linspace(0, 1, 5, dtype=F64)  # rotations about the common optical axis
        cs, sn, zero, one = roll.cos(), roll.sin(), torch.zeros(5, dtype=F64), torch.ones(5, dtype=F64)
        Rroll = torch.stack([cs, -sn, zero, sn, cs, zero, zero, zero, one], dim=-1).reshape(5, 3, 3)
        R = Rroll @ Rz
        c = torch.randn(5, 3, generator=torch.Generator().manual_seed(20), dtype=F64)
        if case == "coincident":
            c = c[:1].expand(5, 3)
        t = -(R @ c[..., None])[..., 0]
    Rn, tn, sim = normalize_scene(R, t)
    assert torch.isfinite(Rn).all() and torch.isfinite(tn).all() and torch.isfinite(sim.scale)
    _check_normalised(R, t, Rn, tn, sim)
    if case == "single":
        torch.testing.assert_close(tn[0], torch.tensor([0.0, 0.0, 1.0], dtype=F64))


def test_normalize_scene_float32():
    R, t = (x.float() for x in look_at_scene(5, seed=21))
    Rn, tn, sim = normalize_scene(R, t)
    assert Rn.dtype == F32
    torch.testing.assert_close(Rn[0], torch.eye(3), atol=1e-5, rtol=0)
    R2, t2 = denormalize_scene(Rn, tn, sim)
    torch.testing.assert_close(R2, R, atol=1e-5, rtol=0)
    torch.testing.assert_close(t2, t, atol=1e-4, rtol=0)


# ----------------------------------------------------------------------------------------------
# degenerate input


def _clean(n=2, grid=4):
    R, t, K, boxes = random_cameras(n, seed=22)
    return cameras_to_rays(R, t, K, boxes, grid=grid), K, boxes


def _parallel_rays():
    rays, K, boxes = _clean()
    d = torch.tensor([0.3, -0.2, 0.9], dtype=F64).expand(2, 16, 3)
    p = torch.randn(2, 16, 3, generator=torch.Generator().manual_seed(23), dtype=F64)
    return torch.cat([d, torch.linalg.cross(p, d)], dim=-1), boxes


def _planar_rays():
    rays, K, boxes = _clean()
    d = rays[..., :3].clone()
    d[..., 1] = 0  # all directions in one plane through the centre
    d = torch.nn.functional.normalize(d, dim=-1)
    c = torch.zeros(2, 16, 3, dtype=F64)
    return torch.cat([d, torch.linalg.cross(c, d)], dim=-1), boxes


def _nan_rays():
    rays, K, boxes = _clean()
    rays = rays.clone()
    rays[1, 5, 4] = float("nan")
    return rays, boxes


def _inf_rays():
    rays, K, boxes = _clean()
    rays = rays.clone()
    rays[0, 0, 0] = float("inf")
    return rays, boxes


def _zero_direction():
    rays, K, boxes = _clean()
    rays = rays.clone()
    rays[0, 3, :3] = 0
    return rays, boxes


DEGENERATE = {
    "nan": (_nan_rays, "NaN or Inf"),
    "inf": (_inf_rays, "NaN or Inf"),
    "parallel": (_parallel_rays, "parallel"),
    "planar": (_planar_rays, "homography"),
    "zero_direction": (_zero_direction, "zero-norm"),
}


@pytest.mark.parametrize("name", sorted(DEGENERATE))
@pytest.mark.parametrize("fn", ["plain", "robust", "fixed_K"])
def test_degenerate_rays_raise(name, fn):
    make, msg = DEGENERATE[name]
    rays, boxes = make()
    if fn == "fixed_K":
        if name == "planar":
            pytest.skip("a planar bundle has a valid (rank-3) rotation fit with known K")
        _, K, _ = _clean()
        with pytest.raises(ValueError, match=msg):
            rays_to_cameras_fixed_K(rays, K, boxes, grid=4)
        return
    solve = rays_to_cameras if fn == "plain" else rays_to_cameras_robust
    with pytest.raises(ValueError, match=msg):
        solve(rays, boxes, grid=4)


def test_too_few_rays_raise():
    R, t, K, boxes = random_cameras(2, seed=24)
    rays = cameras_to_rays(R, t, K, boxes, grid=1)
    for solve in (rays_to_cameras, rays_to_cameras_robust):
        with pytest.raises(ValueError, match="at least 4 rays"):
            solve(rays, boxes, grid=1)
    rays, K, boxes = _clean()
    w = torch.zeros(2, 16, dtype=F64)
    w[:, :3] = 1
    with pytest.raises(ValueError, match="at least 4 rays with positive weight"):
        rays_to_cameras_robust(rays, boxes, grid=4, weights=w)


def test_mismatched_shapes_raise():
    rays, K, boxes = _clean()
    with pytest.raises(ValueError, match="crop_boxes must have shape"):
        rays_to_cameras(rays, boxes[:1], grid=4)
    with pytest.raises(ValueError, match="grid=5 implies 25"):
        rays_to_cameras(rays, boxes, grid=5)
    with pytest.raises(ValueError, match=r"\(N, P, 6\)"):
        rays_to_cameras(rays[..., :5], boxes, grid=4)
    with pytest.raises(ValueError, match="K must have shape"):
        rays_to_cameras_fixed_K(rays, K[:1], boxes, grid=4)
    with pytest.raises(ValueError, match="weights must have shape"):
        rays_to_cameras_robust(rays, boxes, grid=4, weights=torch.ones(2, 15, dtype=F64))
    with pytest.raises(ValueError, match="t must have shape"):
        cameras_to_rays(torch.eye(3, dtype=F64).expand(2, 3, 3), torch.zeros(3, 3, dtype=F64), K, boxes)
    with pytest.raises(ValueError, match="image_sizes must have shape"):
        ndc_coordinates(boxes, torch.ones(3, 2, dtype=F64))
    with pytest.raises(ValueError, match="empty crop box"):
        cell_centers(torch.tensor([[0.0, 0.0, 0.0, 10.0]]))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_round_trip_cuda():
    R, t, K, boxes = (x.cuda() for x in random_cameras(16, seed=25))
    rays = cameras_to_rays(R, t, K, boxes)
    R2, t2, K2 = rays_to_cameras(rays, boxes)
    assert R2.device.type == "cuda"
    assert_cameras_close(R.cpu(), t.cpu(), K.cpu(), R2.cpu(), t2.cpu(), K2.cpu(), 1e-4, 1e-6, 1e-6)
    R3, t3, _ = rays_to_cameras_robust(rays.float(), boxes.float())
    assert rotation_error_deg(R3.cpu(), R.cpu()).max() < 1e-2
    Rn, tn, sim = normalize_scene(R, t)
    assert Rn.device.type == "cuda" and torch.isfinite(tn).all()
