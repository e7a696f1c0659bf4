"""The matcher cascade of the SfM stage: where the first pass leaves images out, a stronger pass on their
pairs adds its keypoints and matches to the one database, and SfM with its checks runs again."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pycolmap
import pytest
from scipy.spatial.transform import Rotation

from rayinit.solution import Solution
from rayinit.stages import images, sfm
from rayinit.stages.sfm import features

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
    assert result.record.report["sfm"]["cascade"] == result.cascade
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


def test_where_the_first_pass_posed_none_the_later_pass_holds_the_given_focal(tmp_path, monkeypatch,
                                                                              fox_subset):
    image_set = images.main(images.confs["fast"], fox_subset(FOX4), tmp_path / "work")
    weak = {**features.confs["xfeat-lighterglue"], "extractor": {"name": "xfeat", "max_keypoints": 8},
            "max_size": 128}
    monkeypatch.setitem(features.confs, "weak", weak)
    monkeypatch.setitem(features.confs, "weak+lighterglue", {**weak, "then": ["xfeat-lighterglue"]})
    conf = {**sfm.confs["fast"], "features": "weak+lighterglue"}
    asked = []

    def held_focal(given):  # a focal unlike the 1.2 x prior, the same for the shared camera
        asked.append(len(given))
        return np.full(len(given), 0.9 * max(given[0].work_size)), "predicted"

    result = sfm.main(conf, image_set, tmp_path / "sfm", held_focal=held_focal)
    (record,) = result.cascade
    assert asked == [4] and record["fixed_intrinsics"] and record["held_focal"] == "predicted"
    assert result.n_registered >= 2
    posed = np.flatnonzero(result.solution.posed)
    focal = 0.9 * max(image_set[0].work_size)
    np.testing.assert_allclose(result.solution.K[posed][:, [0, 1], [0, 1]], focal, rtol=1e-9)

    plain = sfm.main(conf, image_set, tmp_path / "plain")  # without one: the priors' focal held
    assert plain.cascade[0]["held_focal"] == "prior"
    posed = np.flatnonzero(plain.solution.posed)
    np.testing.assert_allclose(plain.solution.K[posed][:, 0, 0], image_set[0].prior_focal, rtol=1e-9)


def test_held_focals_are_those_the_fallback_places_with(tmp_path, fox_subset):
    from rayinit.stages import fallback
    from rayinit.stages.fallback import align

    image_set = images.main(images.confs["fast"], fox_subset(FOX4[:3]), tmp_path / "work")
    focals, source = fallback.learned_focals({"predict": {"steps": 2}}, image_set)
    prediction = fallback.predict(image_set, {"predict": {"steps": 2}})[0]
    K, _, how = align.choose_intrinsics(align.confs["default"], prediction, image_set, None,
                                        np.ones(3, dtype=bool))
    np.testing.assert_allclose(focals, (K[:, 0, 0] + K[:, 1, 1]) / 2)
    assert source == "+".join(sorted(set(how))) and len(set(focals.round(6))) == 1  # one shared camera
    assert fallback.learned_focals({"model": str(tmp_path / "missing.safetensors")}, image_set) == (
        None, "prior")


def test_rayinit_run_gives_the_sfm_stage_the_fallbacks_focal_in_auto_mode_only(tmp_path, monkeypatch,
                                                                                fox_subset):
    from rayinit import run
    from rayinit.stages import fallback

    folder = fox_subset(FOX4[:2])
    given = {}

    def stop(conf, image_set, work_dir, held_focal=None):
        given["held"] = held_focal
        raise RuntimeError("stopped after the SfM stage's arguments")

    monkeypatch.setattr(sfm, "main", stop)
    monkeypatch.setattr(fallback, "learned_focals", lambda conf, image_set: (conf["model"], len(image_set)))
    for mode, expected in (("auto", ("default", 2)), ("sfm", None)):
        with pytest.raises(RuntimeError, match="stopped after"):
            run.main(folder, tmp_path / f"out_{mode}", mode=mode, features="sift")
        held = given.pop("held")
        assert (held if held is None else held(images.main(images.confs["fast"], folder,
                                                           tmp_path / f"w_{mode}"))) == expected


def test_a_first_conf_is_kept_only_where_it_poses_every_image(tmp_path, monkeypatch, fox_subset):
    image_set = images.main(images.confs["fast"], fox_subset(FOX4), tmp_path / "work")
    learned = features.confs["xfeat-lighterglue"]
    weak = {**learned, "extractor": {"name": "xfeat", "max_keypoints": 48}, "max_size": 256}
    monkeypatch.setitem(features.confs, "weak", weak)
    monkeypatch.setitem(features.confs, "sift, then lighterglue", {**learned, "first": "sift"})
    monkeypatch.setitem(features.confs, "weak, then lighterglue", {**learned, "first": "weak"})
    conf = sfm.confs["fast"]

    def never(*args, **kwargs):
        raise AssertionError("the learned matcher ran although the first conf posed every image")

    with monkeypatch.context() as m:
        m.setattr(features, "learned_matches", never)
        kept = sfm.main({**conf, "features": "sift, then lighterglue"}, image_set, tmp_path / "a")
    assert kept.complete and kept.first["features"] == "sift" and kept.first["kept"]
    assert kept.first["posed"] == 4 and kept.database == tmp_path / "a" / "first" / "database.db"
    assert kept.image_set is image_set and kept.record.report["sfm"]["focal_prior"] == {"used": "default"}
    assert kept.record.report["sfm"]["first"] == kept.first

    after = sfm.main({**conf, "features": "weak, then lighterglue"}, image_set, tmp_path / "b")
    alone = sfm.main({**conf, "features": "weak"}, image_set, tmp_path / "weak")
    assert after.first == {"features": "weak", "posed": alone.n_registered, "kept": False,
                           "seconds": after.first["seconds"]} and alone.n_registered < 4
    assert after.complete and after.database == tmp_path / "b" / "database.db"
    assert after.timings["first_weak"] == after.first["seconds"]
