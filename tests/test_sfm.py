"""SfM stage (rayinit.stages.sfm, rayinit.stages.sfm.checks) on real photos: every strategy poses fox; a
forward-facing triple that COLMAP's defaults cannot initialise is posed by ``auto`` through a few-view
strategy; a corrupted pose is rejected by the checks; a wide-baseline turntable triple gives no trusted
model; one thread is deterministic."""

import time
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from scipy.spatial.transform import Rotation

from rayinit import run
from rayinit.database import guidance_matches
from rayinit.io import read_scene, read_transforms
from rayinit.metrics import evaluate_cameras
from rayinit.stages import images, sfm
from rayinit.stages.sfm import checks as sfm_checks

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
FOX8 = ["0014.jpg", "0018.jpg", "0019.jpg", "0021.jpg", "0022.jpg", "0025.jpg", "0026.jpg", "0027.jpg"]
HEAD3 = ["DSC_0010.jpg", "DSC_0030.jpg", "DSC_0050.jpg"]  # ~125 and ~60 degrees apart on a turntable
# forward-facing, small baselines: COLMAP's incremental defaults find no initial pair (16 deg minimum
# triangulation angle); the few-view thresholds do (a draw of benchmarks/sfm_checks_tuning.py)
FLOWER3 = ["026_img027.jpg", "031_img032.jpg", "032_img033.jpg"]


def subset(tmp_path: Path, scene: str, names: list[str]) -> Path:
    if not (SHARED / scene).is_dir():
        pytest.skip(f"shared data not found at {SHARED}")
    d = tmp_path / "in"
    d.mkdir()
    for name in names:
        (d / name).symlink_to(SHARED / scene / "images" / name)
    return d


def truth(scene: str, image_set) -> tuple[np.ndarray, np.ndarray]:
    """Known world-to-camera (R, t) of the images of ``image_set`` (in its order)."""
    gt = read_scene(SHARED / scene)
    idx = [[p.name for p in gt.images].index(name) for name in image_set.names]
    cams = gt.cameras.subset(idx)
    return cams.R, cams.t


def rot15(sol, scene: str, image_set) -> float:
    R, t = truth(scene, image_set)
    return evaluate_cameras(sol.R, sol.t, R, t, valid=sol.posed)["rot@15"]


@pytest.fixture(scope="module")
def fox_db(tmp_path_factory):
    """8 fox views with features and matches (one database for every strategy)."""
    tmp = tmp_path_factory.mktemp("fox")
    d = subset(tmp, "fox", FOX8)
    image_set = images.main(images.confs["fast"], d, tmp / "work")
    result = sfm.main({**sfm.confs["fast"], "mapping": False}, image_set, tmp / "sfm")
    return {"images": image_set, "db": result.database, "tmp": tmp}


@pytest.mark.parametrize("strategy", list(sfm.strategies))
def test_each_strategy_poses_fox(fox_db, strategy):
    """Every strategy, as it is (no checks), poses the 8 neighbouring fox views to within 5 deg."""
    conf = {**sfm.confs["fast"], "strategy": strategy, "verify": False}
    result = sfm.map_database(conf, fox_db["images"], fox_db["db"], fox_db["tmp"] / strategy)
    assert result.strategy == strategy and result.complete
    R, t = truth("fox", fox_db["images"])
    m = evaluate_cameras(result.solution.R, result.solution.t, R, t)
    assert m["rot@5"] == 1.0, (strategy, np.max(m["rot_errors"]))


def test_auto_stops_at_incremental_when_it_poses_everything(fox_db):
    result = sfm.map_database(sfm.confs["fast"], fox_db["images"], fox_db["db"], fox_db["tmp"] / "auto")
    assert result.strategy == "incremental" and result.complete
    assert [c["strategy"] for c in result.report["candidates"]] == ["incremental"]
    assert all(r["strategy"] == "incremental" and all(r["incremental"]["checks"].values())
               for r in result.report["images"])


def test_auto_poses_a_forward_facing_triple_that_the_defaults_cannot(tmp_path):
    d = subset(tmp_path, "train_real/llff_flower", FLOWER3)
    image_set = images.main(images.confs["default"], d, tmp_path / "work")
    result = sfm.main({**sfm.confs["default"], "mapping": False}, image_set, tmp_path / "sfm")
    plain = {**sfm.confs["default"], "strategy": "incremental", "verify": False}
    assert sfm.map_database(plain, image_set, result.database, tmp_path / "inc").reconstruction is None
    auto = sfm.map_database(sfm.confs["default"], image_set, result.database, tmp_path / "auto")
    assert auto.complete and auto.strategy == "incremental_fewview"
    assert rot15(auto.solution, "train_real/llff_flower", image_set) == 1.0
    assert auto.report["candidates"][0] == {"strategy": "incremental", "models": 0, "seconds": pytest.approx(
        auto.report["candidates"][0]["seconds"]), "registered": 0, "passed": 0}
    assert {r["strategy"] for r in auto.report["images"]} == {"incremental_fewview"}


def _perturbed(rec: pycolmap.Reconstruction, name: str, degrees: float) -> pycolmap.Reconstruction:
    """A copy of ``rec`` with the image ``name`` turned by ``degrees`` about its camera's y axis."""
    out = pycolmap.Reconstruction(rec)
    image = next(im for im in out.images.values() if im.name == name)
    pose = image.cam_from_world().matrix()
    turn = Rotation.from_rotvec([0.0, np.radians(degrees), 0.0]).as_matrix()
    out.frames[image.frame_id].rig_from_world = pycolmap.Rigid3d(
        pycolmap.Rotation3d(turn @ pose[:, :3]), turn @ pose[:, 3])
    return out


def test_checks_reject_a_pose_turned_by_30_degrees(fox_db):
    conf = {**sfm.confs["fast"], "strategy": "incremental", "verify": False}
    good = sfm.map_database(conf, fox_db["images"], fox_db["db"], fox_db["tmp"] / "good").reconstruction
    name = fox_db["images"][3].work_name
    bad = sfm_checks.Candidate("incremental", _perturbed(good, name, 30.0), 1)
    choice = sfm_checks.choose(sfm_checks.confs["default"], [bad], fox_db["images"])
    assert choice.strategy == "incremental" and choice.solution.posed.sum() == 7
    assert not choice.solution.posed[3]
    checks = choice.report["images"][3]["incremental"]["checks"]
    assert not checks["reprojection"] and choice.report["images"][3]["strategy"] is None
    assert choice.solution.info["sfm_untrusted"] == [fox_db["images"][3].name]
    others = [r for k, r in enumerate(choice.report["images"]) if k != 3]
    assert all(all(r["incremental"]["checks"].values()) for r in others)
    # the chosen model is a copy: the candidate keeps its 8 images
    assert bad.reconstruction.num_reg_images() == 8


def test_disagreeing_models_lose_the_images_they_disagree_on():
    """Two candidates whose per-image evidence passes but whose rotations of image 2 differ by 30 deg:
    image 2 fails ``agreement`` in both (either may be the wrong one), the others are kept."""
    stats = {"observations": 500, "reprojection_px": 0.5, "in_front": 1.0,
             "median_nearest_angle_deg": 10.0,
             **{f"points_over_{a}deg": 400 for a in sfm_checks.TRI_ANGLES},
             **{f"group_rank_{k}": 0 for k in sfm_checks.LINKS}}
    rots = {i: Rotation.from_rotvec([0, 0.3 * i, 0]).as_matrix() for i in range(4)}
    turned = {**rots, 2: Rotation.from_rotvec([0, np.radians(30), 0]).as_matrix() @ rots[2]}
    world = Rotation.from_rotvec([0.2, 0.1, -0.4]).as_matrix()  # any world frame of the second model
    second = {i: R @ world for i, R in turned.items()}
    evidence = [("incremental", {i: stats for i in range(4)}, rots),
                ("global", {i: stats for i in range(4)}, second)]
    chosen, checks, disagreements = sfm_checks.decide(sfm_checks.confs["default"], evidence)
    assert chosen == "incremental"
    assert [all(c.values()) for c in checks["incremental"].values()] == [True, True, False, True]
    assert not checks["global"][2]["agreement"] and set(disagreements) == {"incremental", "global"}
    assert disagreements["global"][2] == pytest.approx(30.0, abs=0.5)
    same = [evidence[0], ("global", evidence[1][1], {i: R @ world for i, R in rots.items()})]
    assert sfm_checks.decide(sfm_checks.confs["default"], same)[2] == {}
    # a third candidate that agrees with the first decides the vote; "both" fails the image in the two
    # candidates of the first disagreement (pair order), and the third is left unopposed
    third = evidence + [("global_fewview", evidence[0][1], {i: R @ world.T for i, R in rots.items()})]
    _, checks, _ = sfm_checks.decide(sfm_checks.confs["default"], third)
    assert checks["incremental"][2]["agreement"] and checks["global_fewview"][2]["agreement"]
    assert not checks["global"][2]["agreement"]
    _, checks, _ = sfm_checks.decide({**sfm_checks.confs["default"], "disagreement": "both"}, third)
    assert [checks[name][2]["agreement"] for name in ("incremental", "global", "global_fewview")] == \
        [False, False, True]
    # three candidates that all disagree on image 2 (no two agree): the first (COLMAP's mapper) keeps it
    # with ties_to_first, none without
    fourth = [evidence[0], evidence[1], ("global_fewview", evidence[0][1],
              {**rots, 2: Rotation.from_rotvec([np.radians(30), 0, 0]).as_matrix() @ rots[2]})]
    _, checks, _ = sfm_checks.decide(sfm_checks.confs["default"], fourth)
    assert [checks[name][2]["agreement"] for name in ("incremental", "global", "global_fewview")] == \
        [True, False, False]
    _, checks, _ = sfm_checks.decide({**sfm_checks.confs["default"], "ties_to_first": False}, fourth)
    assert not any(checks[name][2]["agreement"] for name in ("incremental", "global", "global_fewview"))


def test_one_thread_is_deterministic(tmp_path):
    d = subset(tmp_path, "train_real/llff_flower", FLOWER3)
    image_set = images.main(images.confs["default"], d, tmp_path / "work")
    conf = {**sfm.confs["default"], "num_threads": 1}
    a = sfm.main(conf, image_set, tmp_path / "a").solution
    b = sfm.main(conf, image_set, tmp_path / "b").solution
    assert a.posed.all() and np.array_equal(a.R, b.R) and np.array_equal(a.t, b.t)


def test_fox_auto_mode_registers_all_by_sfm(tmp_path):
    """8 neighbouring fox views, default settings: SfM registers every image, rotation@15 = 100% (and
    @5) against the known COLMAP poses, centres within 5% of the scene scale."""
    d = subset(tmp_path, "fox", FOX8)
    t0 = time.perf_counter()
    report = run.main(d, tmp_path / "out", mode="auto")
    seconds = time.perf_counter() - t0
    assert [r["source"] for r in report["images"]] == ["sfm"] * 8
    assert "predict" not in report["timings"] and "refine" not in report["timings"]
    out = read_transforms(tmp_path / "out" / "transforms.json")
    gt = read_scene(SHARED / "fox" / "transforms.json")
    gt = gt.subset([gt.names.index(n) for n in out.names])
    m = evaluate_cameras(out.cameras.R, out.cameras.t, gt.cameras.R, gt.cameras.t)
    print(f"fox auto: rot@15 {m['rot@15']:.2f}, rot@5 {m['rot@5']:.2f}, median rotation error "
          f"{np.median(m['rot_errors']):.2f} deg, cc@0.05 {m['cc@0.05']:.2f}, {seconds:.1f} s "
          f"(sfm {report['timings']['sfm']:.1f} s)")
    assert m["rot@15"] == 1.0 and m["rot@5"] == 1.0 and m["cc@0.05"] == 1.0
    assert all(r["observations"] > 200 and r["reprojection_error_px"] < 1.5 for r in report["images"])
    # SfM intrinsics are close to the known ones (focal within 5%)
    assert np.allclose(out.cameras.K[:, 0, 0], gt.cameras.K[:, 0, 0], rtol=0.05)


def test_turntable_triple_gives_no_trusted_model(tmp_path):
    """Three views 60-125 degrees apart on a turntable: on SIFT matches the mapper may register them on
    the static background with a handful of points; the trust rule rejects that, and --mode sfm fails
    clearly."""
    d = subset(tmp_path, "ethiopian_head", HEAD3)
    image_set = images.main(images.confs["default"], d, tmp_path / "work")
    result = sfm.main(sfm.confs["default"], image_set, tmp_path / "sfm")
    assert result.reconstruction is None and result.n_registered == 0 and not result.complete
    assert result.database.is_file()
    with pytest.raises(run.RunError, match="SfM built no usable model"):
        run.main(d, tmp_path / "out", mode="sfm", features="sift")
    assert not (tmp_path / "out").exists()


def test_images_outside_the_largest_linked_group_fail():
    linked = {"observations": 500, "reprojection_px": 0.5, "in_front": 1.0,
              "median_nearest_angle_deg": 10.0,
              **{f"points_over_{a}deg": 400 for a in sfm_checks.TRI_ANGLES},
              **{f"group_rank_{k}": 0 for k in sfm_checks.LINKS}}
    apart = {**linked, "group_rank_15": 1}
    rots = {i: Rotation.from_rotvec([0, 0.3 * i, 0]).as_matrix() for i in range(5)}
    stats = {0: linked, 1: linked, 2: linked, 3: apart, 4: apart}
    chosen, checks, _ = sfm_checks.decide(sfm_checks.confs["default"], [("global", stats, rots)])
    assert chosen == "global" and [c["linked"] for c in checks["global"].values()] == [True] * 3 + [False] * 2


def test_two_view_evidence_agrees_with_a_good_model_and_catches_a_turned_image(fox_db):
    """The model's relative rotations against each verified pair's own essential matrix: within a few
    degrees on fox (pairs verified as a homography, the wall behind the fox, give none); an image turned
    by 30 degrees disagrees with each of its pairs by about 30 and is vetoed, the others keep at least as
    many agreeing pairs as disagreeing ones."""
    conf = {**sfm.confs["fast"], "strategy": "incremental", "verify": False}
    good = sfm.map_database(conf, fox_db["images"], fox_db["db"], fox_db["tmp"] / "tv").reconstruction
    pairs = [p for p in guidance_matches(fox_db["db"], fox_db["images"]) if p.verified]
    stats = sfm_checks.image_stats(good, fox_db["images"], pairs)
    found = [len(s["two_view"]) for s in stats.values()]
    # every image has evidence; 7 of the 28 pairs give a relative pose with the one shared camera (8 with a
    # camera per image): the rest are verified as homographies (the wall) or have under 15 inliers
    assert min(found) >= 1 and sum(found) >= 12
    assert max(deg for s in stats.values() for deg, _ in s["two_view"]) < 3.0
    name = fox_db["images"][3].work_name
    turned = sfm_checks.image_stats(_perturbed(good, name, 30.0), fox_db["images"], pairs)
    assert all(25.0 < deg < 35.0 for deg, _ in turned[3]["two_view"])
    unlimited = {**sfm_checks.confs["sift"], "two_view_veto_max_observations": 10**9}
    checks = {i: sfm_checks._passes(unlimited, s) for i, s in turned.items()}
    assert not checks[3]["two_view"] and all(c["two_view"] for i, c in checks.items() if i != 3)
    # by default an image seeing this many points is fixed by them: no veto from its pairs
    assert turned[3]["observations"] >= sfm_checks.confs["sift"]["two_view_veto_max_observations"]
    assert sfm_checks._passes(sfm_checks.confs["sift"], turned[3])["two_view"]


def test_two_view_evidence_only_where_a_rule_reads_it_changes_no_decision(fox_db):
    """``choose`` estimates the pairs' geometries only for images seeing fewer points than
    ``evidence_limit`` (the most of a run's checks time): the same outcome of every check as with the
    evidence of every image, on fox and on fox with an image turned by 30 degrees, with each limit."""
    conf = {**sfm.confs["fast"], "strategy": "incremental", "verify": False}
    good = sfm.map_database(conf, fox_db["images"], fox_db["db"], fox_db["tmp"] / "ev").reconstruction
    pairs = [p for p in guidance_matches(fox_db["db"], fox_db["images"]) if p.verified]
    name = fox_db["images"][3].work_name
    for rec in (good, _perturbed(good, name, 30.0)):
        full = sfm_checks.image_stats(rec, fox_db["images"], pairs)
        points = sorted(s["observations"] for s in full.values())
        for limit in (points[0], points[3] + 1, points[-1] + 1):  # none, some, every image
            checks = {**sfm_checks.confs["sift"], "min_observations": limit - 1,
                      "two_view_veto_max_observations": limit}
            assert sfm_checks.evidence_limit(checks) == limit
            some = sfm_checks.image_stats(rec, fox_db["images"], pairs, limit)
            assert {i for i, s in some.items() if "two_view" in s} == \
                {i for i, s in full.items() if s["observations"] < limit}
            assert all(some[i]["two_view"] == full[i]["two_view"] for i in some if "two_view" in some[i])
            assert {i: sfm_checks._passes(checks, s) for i, s in some.items()} == \
                {i: sfm_checks._passes(checks, s) for i, s in full.items()}


def _stats(observations: int, two_view: list) -> dict:
    return {"observations": observations, "reprojection_px": 0.5, "in_front": 1.0,
            "median_nearest_angle_deg": 10.0,
            **{f"points_over_{a}deg": 400 for a in sfm_checks.TRI_ANGLES},
            **{f"group_rank_{k}": 0 for k in sfm_checks.LINKS}, "two_view": two_view}


def test_few_points_pass_where_the_pairs_own_geometry_confirms_the_pose():
    conf = sfm_checks.confs["sift"]
    few = conf["min_observations"] - 5
    assert not sfm_checks._passes(conf, _stats(few, []))["observations"]  # points alone: too few
    assert sfm_checks._passes(conf, _stats(few, [[1.2, 80]]))["observations"]  # one pair confirms it
    assert not sfm_checks._passes(conf, _stats(few, [[1.2, 80], [9.0, 80]]))["observations"]  # one is off
    assert not sfm_checks._passes(conf, _stats(few, [[1.2, 12]]))["observations"]  # too few inliers
    assert not sfm_checks._passes(conf, _stats(conf["two_view_min_observations"] - 1, [[1.2, 80]]))[
        "observations"]
    seen = conf["two_view_veto_max_observations"] - 10
    vetoed = sfm_checks._passes(conf, _stats(seen, [[40.0, 200], [35.0, 90], [2.0, 300]]))
    assert vetoed["observations"] and not vetoed["two_view"]  # two of three pairs contradict it
    assert sfm_checks._passes(conf, _stats(seen, [[40.0, 200], [2.0, 300]]))["two_view"]  # a tie stands
    many = conf["two_view_veto_max_observations"]  # an image fixed by its points: no veto
    assert sfm_checks._passes(conf, _stats(many, [[40.0, 200], [35.0, 90], [2.0, 300]]))["two_view"]
    off = {**conf, "two_view_pairs": 0, "two_view_veto_deg": 0.0}
    assert not sfm_checks._passes(off, _stats(few, [[1.2, 80]]))["observations"]
    assert sfm_checks._passes(off, _stats(seen, [[40.0, 200]]))["two_view"]
