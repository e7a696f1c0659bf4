"""Alignment, sample choice and the refinement recipe (rayinit.similarity, rayinit.stages.fallback.align,
rayinit.stages.refine)."""

from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from scipy.spatial.transform import Rotation

from rayinit.conventions import (
    apply_similarity,
    camera_centers,
    intrinsics_matrix,
    world_to_camera_from_centers,
)
from rayinit.epipolar import fundamental_matrix, sampson_distances
from rayinit.image_set import ImageSet, InputImage
from rayinit.io import read_scene
from rayinit.metrics import evaluate_cameras, rotation_angle_deg
from rayinit.similarity import fit_similarity
from rayinit.solution import Solution
from rayinit.stages import fallback, images, refine, sfm
from rayinit.stages.fallback import align

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
FOX8 = ["0014.jpg", "0018.jpg", "0019.jpg", "0021.jpg", "0022.jpg", "0025.jpg", "0026.jpg", "0027.jpg"]


def look_at_rig(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera OpenCV cameras on a sphere of radius 4 looking at the origin."""
    rng = np.random.default_rng(seed)
    c = rng.normal(size=(n, 3))
    c = 4 * c / np.linalg.norm(c, axis=1, keepdims=True)
    R = []
    for ci in c:
        z = -ci / np.linalg.norm(ci)
        x = np.cross(rng.normal(size=3), z)
        x /= np.linalg.norm(x)
        R.append(np.stack([x, np.cross(z, x), z]))
    R = np.array(R)
    return R, world_to_camera_from_centers(R, c)


def random_similarity(seed: int = 1):
    rng = np.random.default_rng(seed)
    return 0.3 + rng.random(), Rotation.random(random_state=seed).as_matrix(), rng.normal(size=3) * 5


def perturb(R, t, deg, seed, center_noise=0.0):
    rng = np.random.default_rng(seed)
    noise = Rotation.from_rotvec(rng.normal(size=(len(R), 3)) * np.radians(deg) / np.sqrt(3)).as_matrix()
    R2 = noise @ R
    c = camera_centers(R, t) + rng.normal(size=(len(R), 3)) * center_noise
    return R2, world_to_camera_from_centers(R2, c)


def test_fit_similarity_exact_for_three_and_two_cameras():
    R, t = look_at_rig(5)
    s, Q, T = random_similarity()
    R_dst, t_dst = apply_similarity(R, t, s, Q, T)
    for k, method in ((5, "umeyama"), (3, "umeyama"), (2, "rotations")):
        sim = fit_similarity(R[:k], t[:k], R_dst[:k], t_dst[:k])
        assert sim.method == method
        assert np.isclose(sim.scale, s) and np.allclose(sim.rotation, Q, atol=1e-9)
        R_al, t_al = sim.apply(R, t)  # all cameras, also those not fitted
        assert np.allclose(R_al, R_dst, atol=1e-9) and np.allclose(t_al, t_dst, atol=1e-8)
    with pytest.raises(ValueError, match="at least 2"):
        fit_similarity(R[:1], t[:1], R_dst[:1], t_dst[:1])


def test_two_camera_rule_takes_rotation_from_orientations():
    """With 2 common cameras and a wrong predicted baseline direction, the rotation still comes out right
    (from the orientations) and the scale from the baseline length."""
    R, t = look_at_rig(4, seed=3)
    s, Q, T = random_similarity(2)
    R_dst, t_dst = apply_similarity(R, t, s, Q, T)
    c = camera_centers(R, t)
    c_bad = c.copy()
    c_bad[1] = c[0] + Rotation.from_rotvec([0, 0, 0.4]).apply(c[1] - c[0])  # baseline turned 23 deg
    sim = fit_similarity(R[:2], world_to_camera_from_centers(R[:2], c_bad[:2]), R_dst[:2], t_dst[:2])
    assert np.allclose(sim.rotation, Q, atol=1e-9) and np.isclose(sim.scale, s)
    assert sim.center_residual > 0.1  # the disagreement is reported


def test_collinear_centres_use_the_rotation_rule():
    R, _ = look_at_rig(3, seed=4)
    c = np.array([[0.0, 0, 0], [1, 0.1, 0], [2, 0, 0.05]])  # nearly on a line
    t = world_to_camera_from_centers(R, c)
    s, Q, T = random_similarity(5)
    R_dst, t_dst = apply_similarity(R, t, s, Q, T)
    sim = fit_similarity(R, t, R_dst, t_dst)
    assert sim.method == "rotations" and np.allclose(sim.rotation, Q, atol=1e-9)


def project(K, R, t, X):
    x = (X @ R.T + t) @ K.T
    return x[:, :2] / x[:, 2:]


def synthetic_matches(K, R, t, n_points=200, seed=0):
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n_points, 3))
    out = []
    for i in range(len(R)):
        for j in range(i + 1, len(R)):
            out.append((i, j, project(K[i], R[i], t[i], X), project(K[j], R[j], t[j], X)))
    return out


def test_select_sample_prefers_the_sample_consistent_with_matches():
    R, t = look_at_rig(4)
    K = intrinsics_matrix(np.full(4, 500.0), np.full(4, 500.0), 320, 240)
    matches = synthetic_matches(K, R, t)
    s, Q, T = random_similarity()
    good = dict(zip("Rt", apply_similarity(R, t, s, Q, T), strict=True), K=K)  # same cameras, other world
    bad1 = dict(zip("Rt", perturb(R, t, 10, 1), strict=True), K=K)
    bad2 = dict(zip("Rt", perturb(R, t, 3, 2), strict=True), K=K)
    k, scores = fallback.select_sample([bad1, good, bad2], matches)
    assert k == 1 and scores[1] < 1e-6 < scores[2] < scores[0]
    assert fallback.select_sample([bad1, good], []) == (0, [np.inf, np.inf])


def fake_image_set(n, size=(640, 480)):
    ims = [InputImage(f"im{i}.jpg", Path(f"/x/im{i}.jpg"), size, 1, Path(f"/w/im{i}.jpg"), size, "RGB")
           for i in range(n)]
    return ImageSet(ims, Path("/x"), Path("/w"))


def test_merge_places_unregistered_images_in_the_sfm_world():
    n = 6
    R, t = look_at_rig(n, seed=7)
    K = intrinsics_matrix(np.full(n, 500.0), np.full(n, 510.0), 320, 240)
    image_set = fake_image_set(n)
    sfm_sol = Solution.empty(n)
    for i in (0, 2, 3):  # registered by SfM
        sfm_sol.R[i], sfm_sol.t[i], sfm_sol.K[i], sfm_sol.sources[i] = R[i], t[i], K[i], "sfm"
    s, Q, T = random_similarity(3)
    R_pred, t_pred = apply_similarity(R, t, s, Q, T)
    K_pred = intrinsics_matrix(np.full(n, 450.0), np.full(n, 450.0), 300, 250)
    pred = {"R": R_pred, "t": t_pred, "K": K_pred, "rays": None}
    sol = align.merge(align.confs["default"], pred, image_set, sfm_sol)
    assert sol.sources == ["sfm", "rays", "sfm", "sfm", "rays", "rays"]
    assert np.allclose(sol.R, R, atol=1e-9) and np.allclose(sol.t, t, atol=1e-8)
    assert np.allclose(sol.K[1], K[0])  # same-size SfM camera's intrinsics
    assert sol.info["merge"]["alignment"]["method"] == "umeyama"
    only = align.merge(align.confs["predicted"], pred, image_set, None)
    assert only.sources == ["rays"] * n and np.allclose(only.K, K_pred) and np.allclose(only.R, R_pred)
    # an implausible focal falls back to the 1.2 x longer side prior
    pred["K"] = intrinsics_matrix(np.full(n, 5.0), np.full(n, 5.0), 320, 240)
    prior = align.merge(align.confs["default"], pred, image_set, None)
    assert np.allclose(prior.K[0], intrinsics_matrix(768.0, 768.0, 320, 240)[0])


# ----------------------------------------------------------------------------------------------------
# the recipe on real photos


@pytest.fixture(scope="module")
def fox(tmp_path_factory):
    """Fox: 8 neighbouring views + one unrelated noise image, processing copies and a matched database."""
    if not (SHARED / "fox").is_dir():
        pytest.skip(f"shared data not found at {SHARED}")
    tmp = tmp_path_factory.mktemp("fox")
    (tmp / "in").mkdir()
    for name in FOX8:
        (tmp / "in" / name).symlink_to(SHARED / "fox" / "images" / name)
    noise = np.random.default_rng(0).integers(0, 255, (960, 540, 3), dtype=np.uint8)
    Image.fromarray(noise).save(tmp / "in" / "zz_noise.png")
    image_set = images.main(images.confs["fast"], tmp / "in", tmp / "work")
    result = sfm.main({**sfm.confs["fast"], "mapping": False}, image_set, tmp / "sfm")
    gt = read_scene(SHARED / "fox" / "transforms.json")
    gt = gt.subset([gt.names.index(n) for n in FOX8])
    return {"tmp": tmp, "images": image_set, "database": result.database, "gt": gt}


def gt_solution(fox, deg, seed, sources):
    """GT fox cameras (work pixels) with rotation noise ``deg`` and centre noise deg/100 of the scale; the
    noise image gets the pose of image 0."""
    cams = fox["gt"].cameras
    scale = np.max(np.linalg.norm(cams.centers - cams.centers.mean(0), axis=1))
    R, t = perturb(cams.R, cams.t, deg, seed, center_noise=deg / 100 * scale)
    K = cams.K.copy()
    for i, im in enumerate(fox["images"].images[:8]):
        K[i, 0] /= im.scale[0]
        K[i, 1] /= im.scale[1]
    n = len(fox["images"])
    sol = Solution(np.concatenate([R, R[:1]]), np.concatenate([t, t[:1]]), np.concatenate([K, K[:1]]),
                         np.concatenate([cams.dist, np.zeros((1, 4))]), list(sources) + ["rays"] * (n - 8))
    for i, s in enumerate(sources):
        if s == "sfm":
            sol.R[i], sol.t[i] = cams.R[i], cams.t[i]
    return sol


def test_refinement_recovers_perturbed_fox_poses(fox):
    """10 deg rotation noise on 8 fox views -> the recipe brings every relative rotation under 1 deg; the
    noise image (no matches) keeps its pose."""
    sol = gt_solution(fox, 10.0, seed=0, sources=["rays"] * 8)
    db = fox["tmp"] / "refine.db"
    stats = refine.prepare_database(refine.confs["default"], fox["database"], db, sol, fox["images"])
    out = refine.refine_poses(refine.confs["default"], sol, fox["images"], db, fox["tmp"] / "refine")
    cams = fox["gt"].cameras
    before = evaluate_cameras(sol.R[:8], sol.t[:8], cams.R, cams.t)
    after = evaluate_cameras(out.R[:8], out.t[:8], cams.R, cams.t)
    print(f"fox 10 deg: median rel. rotation error {np.median(before['rot_errors']):.2f} -> "
          f"{np.median(after['rot_errors']):.3f} deg, rot@5 {before['rot@5']:.2f} -> {after['rot@5']:.2f}, "
          f"{stats['strong_pairs']} strong pairs")
    assert np.median(before["rot_errors"]) > 5
    assert np.max(after["rot_errors"]) < 1.0 and after["rot@5"] == 1.0
    assert out.sources[:8].count("rays+ba") == 7 and out.sources[8] == "rays"
    assert out.info["refine"]["images"]["zz_noise.png"]["reason"] == "no observations"
    assert np.allclose(out.R[8], sol.R[8]) and np.allclose(out.t[8], sol.t[8])
    ref = out.info["refine"]["reference"]
    i = fox["images"].names.index(ref)
    assert np.allclose(out.R[i], sol.R[i]) and np.allclose(out.t[i], sol.t[i])  # re-anchored
    assert out.observations[:8].min() > 100 and np.nanmax(out.errors[:8]) < 2.0
    assert len(out.points) > 500 and out.reconstruction is not None


def test_refinement_holds_sfm_poses_fixed(fox):
    sources = ["sfm", "rays", "sfm", "rays", "sfm", "rays", "sfm", "rays"]
    sol = gt_solution(fox, 10.0, seed=1, sources=sources)
    db = fox["tmp"] / "refine_sfm.db"
    refine.prepare_database(refine.confs["default"], fox["database"], db, sol, fox["images"])
    out = refine.refine_poses(refine.confs["default"], sol, fox["images"], db, fox["tmp"] / "refine_sfm")
    fixed = [i for i, s in enumerate(sources) if s == "sfm"]
    assert np.allclose(out.R[fixed], sol.R[fixed]) and np.allclose(out.t[fixed], sol.t[fixed])
    cams = fox["gt"].cameras
    for i in (1, 3, 5, 7):
        assert out.sources[i] == "rays+ba"
        err = rotation_angle_deg(out.R[i].T @ cams.R[i])  # same world as the fixed GT cameras
        assert err < 0.5
        assert np.linalg.norm(camera_centers(out.R[i], out.t[i]) - cams.centers[i]) < 0.05


@pytest.mark.parametrize("scene", ["llff_fortress", "h3ds_0cd3f3c0",
                                   pytest.param("user_cup", marks=pytest.mark.slow),
                                   pytest.param("dtu_scan24", marks=pytest.mark.slow)])
def test_refinement_on_train_real(tmp_path, scene):
    """8 views (every 3rd frame), 10 deg rotation noise. Errors are relative to the reference image (held
    fixed): images linked to it ("anchored") end within 1 deg; groups fitted back onto their initial poses
    keep the initial placement (one of a pair may end worse: bundle adjustment leaves a few per cent
    of images > 2 deg worse than they started); the median over all images does not get worse."""
    base = SHARED / "train_real" / scene
    if not base.is_dir():
        pytest.skip(f"shared data not found at {SHARED}")
    gt = read_scene(base)
    gt = gt.subset(np.arange(len(gt))[::3][:8])
    (tmp_path / "in").mkdir()
    for p in gt.images:
        (tmp_path / "in" / p.name).symlink_to(p)
    image_set = images.main(images.confs["default"], tmp_path / "in", tmp_path / "work")
    database = sfm.main({**sfm.confs["default"], "mapping": False}, image_set, tmp_path / "sfm").database
    cams = gt.cameras
    scale = np.max(np.linalg.norm(cams.centers - cams.centers.mean(0), axis=1))
    R, t = perturb(cams.R, cams.t, 10.0, seed=0, center_noise=0.1 * scale)
    K = cams.K.copy()
    for i, im in enumerate(image_set):
        K[i, 0] /= im.scale[0]
        K[i, 1] /= im.scale[1]
    sol = Solution(R, t, K, cams.dist.copy(), ["rays"] * len(R))
    refine.prepare_database(refine.confs["default"], database, tmp_path / "r.db", sol, image_set)
    out = refine.refine_poses(refine.confs["default"], sol, image_set, tmp_path / "r.db", tmp_path / "r")
    r = image_set.names.index(out.info["refine"]["reference"])

    def errors(Rs):
        rel_true = cams.R @ cams.R[r].T
        return np.array([rotation_angle_deg((Rs[i] @ Rs[r].T).T @ rel_true[i]) for i in range(len(Rs))])

    before, after = errors(sol.R), errors(out.R)
    reasons = [out.info["refine"]["images"][n]["reason"] for n in image_set.names]
    anchored = np.array([x == "anchored" for x in reasons])
    print(f"{scene}: {anchored.sum()} anchored, {reasons.count('fitted back')} fitted back of {len(R)}; "
          f"per-image error (vs reference) median {np.median(before):.2f} -> {np.median(after):.2f} deg, "
          f"anchored {np.median(before[anchored]):.2f} -> {np.median(after[anchored]):.2f}, "
          f"{np.sum(after > before + 2)} image(s) > 2 deg worse")
    assert anchored.sum() >= 1 and np.median(after[anchored]) < 1.0
    assert np.median(after) <= np.median(before)


def test_guidance_matches_verified_and_putative(fox):
    """Guidance matches: fox pairs come verified and agree with the true epipolar geometry; the noise image
    has no verified pair, and a pair appears as putative only where it has no verified geometry."""
    from rayinit.database import guidance_matches

    pairs = guidance_matches(fox["database"], fox["images"], max_per_pair=50)
    sol = gt_solution(fox, 0.0, seed=0, sources=["sfm"] * 8)
    fox_pairs = [p for p in pairs if p.j < 8]
    assert len(fox_pairs) >= 20 and all(p.verified for p in fox_pairs)
    assert all(p.i < p.j and 0 < len(p) <= 50 and p.points_i.shape == p.points_j.shape == (len(p), 2)
               for p in pairs)
    noise = len(fox["images"]) - 1
    assert not any(p.verified for p in pairs if noise in (p.i, p.j))
    for p in fox_pairs:
        F = fundamental_matrix(sol.K[p.i], sol.R[p.i], sol.t[p.i], sol.K[p.j], sol.R[p.j], sol.t[p.j])
        assert np.median(sampson_distances(F, p.points_i, p.points_j)) < 3.0
    everything = guidance_matches(fox["database"], fox["images"], min_verified=10**6, min_putative=1)
    assert everything and not any(p.verified for p in everything)
    assert len(everything) >= len(fox_pairs)
