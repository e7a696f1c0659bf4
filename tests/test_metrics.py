"""Tests for rayinit.metrics (world-to-camera, column-vector OpenCV poses; c = -R^T t)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from rayinit import metrics as M
from rayinit.conventions import camera_centers


def random_rotations(n: int, seed: int) -> np.ndarray:
    return Rotation.random(n, random_state=seed).as_matrix()


def axis_angle(axis, deg: float) -> np.ndarray:
    axis = np.asarray(axis, dtype=float)
    return Rotation.from_rotvec(np.radians(deg) * axis / np.linalg.norm(axis)).as_matrix()


def random_cameras(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera R, t with centres spread around the origin."""
    rng = np.random.default_rng(seed)
    R = random_rotations(n, seed)
    c = rng.normal(size=(n, 3)) * 2.0
    t = -np.einsum("nij,nj->ni", R, c)
    return R, t


def world_similarity(R, t, s, Q, u):
    """Same cameras in a new world frame X' = s Q X + u: R' = R Q^T, c' = s Q c + u, t' = -R' c'."""
    c = camera_centers(R, t)
    R2 = R @ Q.T
    c2 = s * c @ Q.T + u
    t2 = -np.einsum("nij,nj->ni", R2, c2)
    return R2, t2


def naive_errors(R_pred, R_gt):
    """The row-vector formula R_i^T R_j applied as is (wrong for column-vector rotations)."""
    i, j = M.pair_indices(len(R_gt))
    rp = np.swapaxes(R_pred[i], -1, -2) @ R_pred[j]
    rg = np.swapaxes(R_gt[i], -1, -2) @ R_gt[j]
    return M.rotation_angle_deg(np.swapaxes(rp, -1, -2) @ rg)


# ---------------------------------------------------------------------------------------------------
# rotations


def test_pair_indices_order_and_count():
    i, j = M.pair_indices(4)
    assert len(i) == 12
    assert np.all(i != j)
    assert list(zip(i[:3], j[:3], strict=True)) == [(0, 1), (0, 2), (0, 3)]
    assert len(set(zip(i, j, strict=True))) == 12


@pytest.mark.parametrize("deg, expect_pass", [(14.0, True), (16.0, False)])
def test_threshold_14_vs_16_degrees(deg, expect_pass):
    R_gt, _ = random_cameras(5, seed=1)
    R_pred = R_gt.copy()
    k = 2
    R_pred[k] = axis_angle([0.3, -1.0, 0.5], deg) @ R_gt[k]  # camera k off by `deg` (in its own frame)
    err = M.relative_rotation_errors(R_pred, R_gt)
    i, j = M.pair_indices(5)
    involves = (i == k) | (j == k)
    np.testing.assert_allclose(err[involves], deg, atol=1e-9)
    np.testing.assert_allclose(err[~involves], 0.0, atol=1e-9)
    passed = err < 15.0
    np.testing.assert_array_equal(passed, ~involves | expect_pass)
    acc = M.rotation_accuracy(R_pred, R_gt, threshold=15.0)
    assert acc == (1.0 if expect_pass else 12 / 20)


def test_world_rotation_on_the_right_also_off_by_the_same_angle():
    # perturbation applied in the world frame (R_k E): still a deg-angle error for pairs with k
    R_gt, _ = random_cameras(4, seed=2)
    R_pred = R_gt.copy()
    R_pred[0] = R_gt[0] @ axis_angle([1, 2, 3], 16.0)
    err = M.relative_rotation_errors(R_pred, R_gt)
    i, j = M.pair_indices(4)
    np.testing.assert_allclose(err[(i == 0) | (j == 0)], 16.0, atol=1e-9)
    assert M.rotation_accuracy(R_pred, R_gt) == 0.5


def test_world_similarity_invariance_and_naive_formula_is_not():
    R_gt, t_gt = random_cameras(7, seed=3)
    Q = random_rotations(1, seed=33)[0]
    R_pred, t_pred = world_similarity(R_gt, t_gt, s=3.7, Q=Q, u=np.array([5.0, -2.0, 10.0]))

    rot_err = M.relative_rotation_errors(R_pred, R_gt)
    cc_err = M.camera_center_errors(R_pred, t_pred, R_gt, t_gt)
    assert rot_err.shape == (42,) and cc_err.shape == (7,)
    assert np.max(rot_err) < 1e-9
    assert np.max(cc_err) < 1e-9
    assert M.rotation_accuracy(R_pred, R_gt) == 1.0
    assert M.center_accuracy(R_pred, t_pred, R_gt, t_gt) == 1.0

    # the naive R_i^T R_j product of column-vector rotations depends on the world frame
    naive = naive_errors(R_pred, R_gt)
    assert np.max(naive) > 1.0
    # ... and it is the right metric only for transposed (row-vector, PyTorch3D-style) rotations
    T = np.swapaxes
    np.testing.assert_allclose(naive_errors(T(R_pred, 1, 2), T(R_gt, 1, 2)), rot_err, atol=1e-9)


def test_identical_cameras_zero_errors_and_documented_auc():
    R, t = random_cameras(6, seed=4)
    out = M.evaluate_cameras(R, t, R, t)
    assert np.max(out["rot_errors"]) < 1e-12
    assert np.max(out["cc_errors"]) < 1e-12
    for key in ("rot@5", "rot@15", "rot@30", "cc@0.05", "cc@0.1", "cc@0.2"):
        assert out[key] == 1.0
    assert out["rot_auc"] == 1.0  # documented: thresholds 1..180, 0 excluded
    assert out["cc_auc"] == 1.0
    assert M.rotation_auc(np.zeros(10)) == 1.0
    assert M.center_auc(np.zeros(10)) == 1.0
    # threshold 0 would always fail under the strict rule (why it is excluded)
    assert M.accuracy_curve(np.zeros(3), [0.0])[0] == 0.0


def test_angle_precision_tiny_rotations():
    for rad in (1e-6, 1e-8):
        ang = M.rotation_angle_deg(Rotation.from_rotvec([rad, 0.0, 0.0]).as_matrix())
        np.testing.assert_allclose(ang, np.degrees(rad), rtol=1e-6)
    R_gt = random_rotations(3, seed=5)
    R_pred = R_gt.copy()
    R_pred[1] = Rotation.from_rotvec([0.0, 1e-6, 0.0]).as_matrix() @ R_gt[1]
    err = M.relative_rotation_errors(R_pred, R_gt)
    i, j = M.pair_indices(3)
    np.testing.assert_allclose(err[(i == 1) | (j == 1)], 5.729577951e-5, rtol=1e-5)


def test_angle_large_and_near_180():
    for deg in (90.0, 179.0, 179.9999):
        ang = M.rotation_angle_deg(axis_angle([1, 1, 0], deg))
        np.testing.assert_allclose(ang, deg, atol=1e-6)
    assert M.rotation_angle_deg(np.diag([1.0, -1.0, -1.0])) == pytest.approx(180.0)
    # slightly non-orthonormal input: cosine is clipped, no nan
    assert np.isfinite(M.rotation_angle_deg(np.eye(3) * (1 + 1e-12)))


# ---------------------------------------------------------------------------------------------------
# umeyama and centres


def test_umeyama_recovers_known_similarity():
    rng = np.random.default_rng(6)
    src = rng.normal(size=(10, 3))
    Q = random_rotations(1, seed=66)[0]
    dst = 2.5 * src @ Q.T + np.array([1.0, -3.0, 0.5])
    s, R, t = M.umeyama(src, dst)
    assert s == pytest.approx(2.5, abs=1e-12)
    np.testing.assert_allclose(R, Q, atol=1e-12)
    np.testing.assert_allclose(t, [1.0, -3.0, 0.5], atol=1e-12)
    s1, R1, _ = M.umeyama(src, dst, with_scale=False)
    assert s1 == 1.0
    np.testing.assert_allclose(R1, Q, atol=1e-12)


def test_umeyama_planar_points_exact():
    rng = np.random.default_rng(7)
    src = np.c_[rng.normal(size=(8, 2)), np.zeros(8)]  # coplanar: one zero singular value
    Q = random_rotations(1, seed=77)[0]
    dst = 0.3 * src @ Q.T + 4.0
    s, R, t = M.umeyama(src, dst)
    assert np.linalg.det(R) == pytest.approx(1.0)
    assert s == pytest.approx(0.3, abs=1e-12)
    np.testing.assert_allclose(R, Q, atol=1e-10)
    np.testing.assert_allclose(s * src @ R.T + t, dst, atol=1e-12)


def test_umeyama_reflection_safe():
    rng = np.random.default_rng(8)
    src = rng.normal(size=(12, 3)) * np.array([3.0, 2.0, 0.5])
    dst = src * np.array([1.0, 1.0, -1.0])  # mirror image: best orthogonal map is a reflection
    # the unconstrained orthogonal fit is indeed a reflection here
    a, b = src - src.mean(0), dst - dst.mean(0)
    U, _, Vt = np.linalg.svd(b.T @ a)
    assert np.linalg.det(U @ Vt) < 0
    s, R, t = M.umeyama(src, dst)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    # same rotation as an independent Kabsch solver (the best rotation does not depend on the scale)
    R_ref, _ = Rotation.align_vectors(b, a)
    np.testing.assert_allclose(R, R_ref.as_matrix(), atol=1e-8)
    assert 0.0 < s < 1.0  # mirrored axis cannot be matched: shrinks


def test_umeyama_two_points_and_one_point():
    src = np.array([[0.0, 0.0, 0.0], [1.0, 2.0, 2.0]])
    dst = np.array([[5.0, 5.0, 5.0], [5.0, 11.0, 5.0]])
    s, R, t = M.umeyama(src, dst)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    assert s == pytest.approx(2.0)
    np.testing.assert_allclose(s * src @ R.T + t, dst, atol=1e-12)
    s1, R1, t1 = M.umeyama(src[:1], dst[:1])
    assert s1 == 1.0
    np.testing.assert_array_equal(R1, np.eye(3))
    np.testing.assert_allclose(t1, [5.0, 5.0, 5.0])


def test_two_cameras_center_accuracy_trivially_one():
    R_gt, t_gt = random_cameras(2, seed=9)
    R_pred, t_pred = random_cameras(2, seed=99)
    assert M.center_accuracy(R_pred, t_pred, R_gt, t_gt) == 1.0
    assert np.max(M.camera_center_errors(R_pred, t_pred, R_gt, t_gt)) < 1e-12


def test_center_error_scale_is_farthest_from_centroid():
    R = np.repeat(np.eye(3)[None], 4, axis=0)
    c_gt = np.array([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [0.0, 2.0, 0.0], [0.0, 0.0, 2.0]])
    # centroid (0.5, 0.5, 0.5): farthest camera at sqrt(0.25 + 0.25 + 2.25)
    scale = np.sqrt(2.75)
    t_gt = -c_gt
    # prediction: cameras 0..2 exact, camera 3 moved: alignment then spreads the error
    c_pred = c_gt.copy()
    c_pred[3] += [0.0, 0.0, 0.3]
    err = M.camera_center_errors(R, -c_pred, R, t_gt)
    s, Rs, ts = M.umeyama(c_pred, c_gt)
    expect = np.linalg.norm(s * c_pred @ Rs.T + ts - c_gt, axis=1) / scale
    np.testing.assert_allclose(err, expect, atol=1e-12)
    assert err[3] > 0.0


# ---------------------------------------------------------------------------------------------------
# AUC


def test_auc_hand_computed():
    errors = [0.5, 1.5, 2.5, 10.0]
    np.testing.assert_allclose(M.accuracy_curve(errors, [1, 2, 3]), [0.25, 0.5, 0.75])
    assert M.auc(errors, [1, 2, 3]) == pytest.approx(0.5)
    # all errors 90.5 deg: fail for thresholds 1..90, pass for 91..180
    assert M.rotation_auc([90.5, 90.5]) == pytest.approx(0.5)
    assert M.rotation_auc([10.5], max_deg=30) == pytest.approx(20 / 30)
    # centre thresholds 0.05..1.0: 0.12 passes from 0.15 on (18 of 20); strict at equality: 0.1 fails at 0.1
    assert M.center_auc([0.12]) == pytest.approx(0.9)
    assert M.center_auc([0.1]) == pytest.approx(0.9)
    assert M.center_auc([np.inf, 0.0]) == pytest.approx(0.5)
    assert len(M.ROTATION_AUC_THRESHOLDS) == 180 and M.ROTATION_AUC_THRESHOLDS[0] == 1.0
    assert len(M.CENTER_AUC_THRESHOLDS) == 20 and M.CENTER_AUC_THRESHOLDS[1] == 0.1


# ---------------------------------------------------------------------------------------------------
# missing predictions and evaluate_cameras


def test_valid_mask_counts_failures():
    R_gt, t_gt = random_cameras(5, seed=10)
    Q = random_rotations(1, seed=11)[0]
    R_pred, t_pred = world_similarity(R_gt, t_gt, s=0.5, Q=Q, u=np.ones(3))
    R_pred[3] = np.nan  # unregistered image: no prediction
    t_pred[3] = np.nan
    valid = np.array([True, True, True, False, True])
    out = M.evaluate_cameras(R_pred, t_pred, R_gt, t_gt, valid=valid)
    i, j = M.pair_indices(5)
    involves = (i == 3) | (j == 3)
    assert np.all(np.isinf(out["rot_errors"][involves]))
    assert np.max(out["rot_errors"][~involves]) < 1e-9
    assert np.isinf(out["cc_errors"][3])
    assert np.max(np.delete(out["cc_errors"], 3)) < 1e-9
    assert out["rot@15"] == pytest.approx(12 / 20)
    assert out["cc@0.1"] == pytest.approx(4 / 5)
    assert out["rot_auc"] == pytest.approx(12 / 20)
    assert out["cc_auc"] == pytest.approx(4 / 5)
    assert out["n_cameras"] == 5 and out["n_valid"] == 4


def test_invalid_garbage_prediction_does_not_affect_alignment():
    R_gt, t_gt = random_cameras(6, seed=12)
    R_pred, t_pred = R_gt.copy(), t_gt.copy()
    R_pred[0] = random_rotations(1, seed=13)[0]
    t_pred[0] = [1e6, -1e6, 3e5]  # far-off garbage would ruin the similarity fit
    valid = np.array([False, True, True, True, True, True])
    cc = M.camera_center_errors(R_pred, t_pred, R_gt, t_gt, valid=valid)
    assert np.isinf(cc[0]) and np.max(cc[1:]) < 1e-9
    assert M.camera_center_errors(R_pred, t_pred, R_gt, t_gt)[1:].max() > 0.1  # without the mask


def test_evaluate_cameras_keys_and_thresholds():
    R_gt, t_gt = random_cameras(4, seed=14)
    R_pred = R_gt.copy()
    R_pred[1] = axis_angle([0, 0, 1], 20.0) @ R_gt[1]
    out = M.evaluate_cameras(R_pred, t_gt, R_gt, t_gt, rot_thresholds=(15, 25))
    assert set(out) >= {"rot@15", "rot@25", "cc@0.05", "cc@0.1", "cc@0.2", "rot_auc", "cc_auc",
                        "rot_errors", "cc_errors"}
    assert out["rot@15"] == 0.5 and out["rot@25"] == 1.0


def test_torch_inputs():
    torch = pytest.importorskip("torch")
    R_gt, t_gt = random_cameras(3, seed=15)
    R_pred = R_gt.copy()
    R_pred[2] = axis_angle([1, 0, 0], 10.0) @ R_gt[2]
    ref = M.evaluate_cameras(R_pred, t_gt, R_gt, t_gt)
    out = M.evaluate_cameras(
        torch.tensor(R_pred, dtype=torch.float64, requires_grad=True),
        torch.tensor(t_gt),
        torch.tensor(R_gt),
        torch.tensor(t_gt),
        valid=torch.ones(3, dtype=torch.bool),
    )
    np.testing.assert_allclose(out["rot_errors"], ref["rot_errors"], atol=1e-9)
    assert out["rot@5"] == ref["rot@5"]


def test_shape_errors():
    with pytest.raises(ValueError):
        M.relative_rotation_errors(np.zeros((3, 3)), np.zeros((3, 3)))
    with pytest.raises(ValueError):
        M.relative_rotation_errors(np.zeros((2, 3, 3)), np.zeros((3, 3, 3)))
    R = np.repeat(np.eye(3)[None], 3, axis=0)
    with pytest.raises(ValueError):
        M.camera_center_errors(R, np.zeros((3, 3)), R, np.zeros((3, 3)))  # coincident true centres


def test_per_image_rotation_errors_single_out_the_wrong_image():
    R = Rotation.random(5, random_state=3).as_matrix()
    bad = R.copy()
    bad[0] = Rotation.from_rotvec([np.radians(40), 0, 0]).as_matrix() @ R[0]
    err = M.per_image_rotation_errors(bad, R)
    assert err[0] == pytest.approx(40.0) and np.allclose(err[1:], 0.0, atol=1e-9)
    valid = np.array([True, True, False, True, True])
    err = M.per_image_rotation_errors(bad, R, valid=valid)
    assert np.isinf(err[2]) and err[0] == pytest.approx(40.0)
    assert np.isnan(M.per_image_rotation_errors(R, R, valid=np.eye(5, dtype=bool)[0])[0])
