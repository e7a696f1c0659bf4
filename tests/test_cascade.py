"""The matcher cascade of the SfM stage: where the first pass leaves images out, a stronger pass on their
pairs adds its keypoints and matches to the one database, and SfM with its checks runs again."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pycolmap
from scipy.spatial.transform import Rotation

from rayinit.solution import Solution
from rayinit.stages import features, images, sfm

FOX4 = ["0001.jpg", "0012.jpg", "0027.jpg", "0042.jpg"]


def _database_contents(database: Path) -> tuple[dict, dict]:
    db = pycolmap.Database.open(str(database))
    try:
        ids = {im.name: im.image_id for im in db.read_all_images()}
        keypoints = {name: len(db.read_keypoints(i)) for name, i in ids.items()}
        names = sorted(ids)
        matches = {(a, b): np.asarray(db.read_matches(ids[a], ids[b])).reshape(-1, 2)
                   for k, a in enumerate(names) for b in names[k + 1:] if db.exists_matches(ids[a], ids[b])}
    finally:
        db.close()
    return keypoints, matches


def test_a_stronger_pass_poses_what_a_weak_first_pass_left(tmp_path, monkeypatch, fox_subset):
    image_set = images.main(images.confs["fast"], fox_subset(FOX4), tmp_path / "work")
    base = features.confs["xfeat-lighterglue"]
    weak = {**base, "extractor": {"name": "xfeat", "max_keypoints": 48}, "max_size": 256}
    monkeypatch.setitem(features.confs, "weak", weak)
    monkeypatch.setitem(features.confs, "weak+lighterglue", {**weak, "then": ["xfeat-lighterglue"]})
    conf = {**sfm.confs["fast"], "features": "weak"}
    alone = sfm.main(conf, image_set, tmp_path / "alone")
    first_kp, first_matches = _database_contents(alone.database)
    assert alone.n_registered < 4 and not alone.cascade

    result = sfm.main({**conf, "features": "weak+lighterglue"}, image_set, tmp_path / "cascade")
    assert result.n_registered == 4 and result.complete
    (record,) = result.cascade
    left = [image_set[i].name for i in np.flatnonzero(~alone.solution.posed)]
    assert record["features"] == "xfeat-lighterglue" and record["images"] == left and record["posed"] == 4
    assert sfm.report_record(result, {"used": "default"}, 1.0, 4)["cascade"] == result.cascade
    assert {"extraction_xfeat-lighterglue", "matching_xfeat-lighterglue"} <= set(result.timings)

    keypoints, matches = _database_contents(result.database)
    for name, k in keypoints.items():  # the first pass's keypoints first, the stronger pass's after them
        assert k > first_kp[name] + 100
    for pair, m in matches.items():
        old = first_matches.get(pair, np.zeros((0, 2)))
        np.testing.assert_array_equal(m[: len(old)], old)
        a, b = pair
        assert np.all(m[len(old):, 0] >= first_kp[a]) and np.all(m[:, 0] < keypoints[a])
        assert np.all(m[len(old):, 1] >= first_kp[b]) and np.all(m[:, 1] < keypoints[b])
    assert features.missing_packages("weak+lighterglue") == []


def test_cascade_pairs_of_the_images_left_out(tmp_path):
    conf = {**sfm.confs["default"], "pairs": {**sfm.confs["default"]["pairs"], "exhaustive_up_to": 12}}
    image_set = type("Five", (), {"__len__": lambda self: 5})()
    assert features.cascade_pairs(conf, tmp_path / "unused.db", image_set, [1, 3]) == [
        (0, 1), (0, 3), (1, 2), (1, 3), (1, 4), (2, 3), (3, 4)]


def test_no_later_pass_where_the_first_poses_every_image(tmp_path, monkeypatch, fox_subset):
    folder = fox_subset(["0014.jpg", "0019.jpg", "0022.jpg"])
    image_set = images.main(images.confs["fast"], folder, tmp_path / "work")
    monkeypatch.setitem(features.confs, "lighterglue+more",
                        {**features.confs["xfeat-lighterglue"], "then": ["aliked-lightglue"]})

    def never(*args, **kwargs):
        raise AssertionError("a later pass ran although the first posed every image")

    monkeypatch.setattr(features, "stronger_pass", never)
    result = sfm.main({**sfm.confs["fast"], "features": "lighterglue+more"}, image_set, tmp_path / "sfm")
    assert result.complete and result.cascade == []


def _result(rotations: dict[int, np.ndarray], focal: dict[int, float], n: int = 4) -> sfm.SfMResult:
    solution = Solution.empty(n)
    for i, R in rotations.items():
        solution.R[i], solution.K[i] = R, np.diag([focal[i], focal[i], 1.0])
        solution.sources[i] = "sfm"
    return sfm.SfMResult(Path("db"), None, solution)


def test_a_later_model_must_agree_with_the_one_before():
    R = {i: Rotation.from_euler("y", 20 * i, degrees=True).as_matrix() for i in range(4)}
    f = {i: 500.0 for i in range(4)}
    before = _result({0: R[0], 1: R[1], 2: R[2]}, f)
    world = Rotation.from_euler("xyz", [30, -40, 10], degrees=True).as_matrix()  # any world frame
    assert sfm.cascade_disagreement(before, _result({i: R[i] @ world for i in range(4)}, f)) is None
    assert "not more than 3" in sfm.cascade_disagreement(before, _result({0: R[0], 1: R[1], 2: R[2]}, f))
    assert "leaves out" in sfm.cascade_disagreement(
        _result({0: R[0], 1: R[1]}, f), _result({0: R[0], 2: R[2], 3: R[3]}, f))
    turned = {**R, 2: Rotation.from_euler("y", 70, degrees=True).as_matrix()}  # image 2 off by 30 deg
    assert "rotations" in sfm.cascade_disagreement(before, _result(turned, f))
    assert "focal" in sfm.cascade_disagreement(before, _result(R, {**f, 1: 600.0}))


def test_fixed_intrinsics_hold_the_priors_in_every_mapper():
    for name in sfm.strategies:
        free = sfm.mapper_options(name, sfm.confs["default"])
        held = sfm.mapper_options(name, {**sfm.confs["default"], "fixed_intrinsics": True})
        if sfm.strategies[name]["mapper"] == "incremental":
            assert free.ba_refine_focal_length and free.ba_refine_extra_params
            assert not held.ba_refine_focal_length and not held.ba_refine_extra_params
        else:
            ba_free, ba_held = free.mapper.bundle_adjustment, held.mapper.bundle_adjustment
            assert ba_free.refine_focal_length and ba_free.refine_extra_params
            assert not ba_held.refine_focal_length and not ba_held.refine_extra_params
