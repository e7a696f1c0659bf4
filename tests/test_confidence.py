"""Confidence per image and ``rayinit run --unsupported keep|drop``.

Real photos: 6 fox views and one unrelated noise image; the prediction is an oracle (the known cameras,
rotations perturbed by 5 deg), so the test checks what the pipeline makes of the evidence, not a model.
In auto mode SfM poses the 6 views (level ``sfm``) and the noise image keeps the prediction with no
match (``unsupported``); in rays mode bundle adjustment refines the views against a reference image
(``refined``) and the noise image stays ``unsupported``."""

import json
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from PIL import Image
from scipy.spatial.transform import Rotation
from test_run import FOX6, SHARED, noise_folder, oracle, textured, validate_outputs

from rayinit import cli, run
from rayinit.conventions import world_to_camera_from_centers
from rayinit.io import read_ply, read_scene
from rayinit.solution import Solution
from rayinit.stages import fallback
from rayinit.stages.export import confidence

OTHER = "zz_other.png"


# one SfM thread: COLMAP is deterministic, so runs can be compared to the last digit
FAST_ONE_THREAD = {**run.confs["fast"], "sfm": {**run.confs["fast"]["sfm"], "num_threads": 1}}


def fox_and_other(tmp: Path) -> Path:
    """``tmp/in``: links to the 6 fox views and one unrelated textured image (OTHER)."""
    base = SHARED / "fox"
    if not base.is_dir():
        pytest.skip(f"shared data not found at {SHARED}")
    d = tmp / "in"
    d.mkdir()
    for name in FOX6:
        (d / name).symlink_to(base / "images" / name)
    Image.fromarray(textured(540, 960, 9)).save(d / OTHER)
    return d


@pytest.fixture(scope="module")
def fox_runs(tmp_path_factory) -> dict[str, tuple[Path, dict]]:
    """Outputs and reports of auto/keep, auto/drop (the default) and rays/drop on 6 fox views + noise."""
    tmp = tmp_path_factory.mktemp("fox")
    d = fox_and_other(tmp)
    gt = read_scene(SHARED / "fox" / "transforms.json")
    i0 = gt.names.index(FOX6[0])  # the noise image's "true" pose: a copy of one view, moved sideways
    gt.images.append(d / OTHER)
    for attr in ("R", "t", "K", "sizes", "dist"):
        value = getattr(gt.cameras, attr)
        setattr(gt.cameras, attr, np.concatenate([value, value[i0:i0 + 1]]))
    gt.cameras.models = [*gt.cameras.models, gt.cameras.models[i0]]
    gt.cameras.t[-1] += np.array([0.3, 0.0, 0.1])
    runs = {}
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(fallback, "predict", oracle(gt, deg=5.0))
        for key, mode, policy in (("auto_keep", "auto", "keep"), ("auto_drop", "auto", None),
                                  ("rays_drop", "rays", None)):
            out = tmp / key
            kwargs = {"unsupported": policy} if policy else {}
            runs[key] = out, run.main(d, out, mode=mode, conf=FAST_ONE_THREAD, **kwargs)
    return runs


def levels(report: dict) -> list[str]:
    return [r["confidence"]["level"] for r in report["images"]]


def test_levels_on_real_photos(fox_runs):
    _, auto = fox_runs["auto_drop"]
    assert levels(auto) == ["sfm"] * 6 + ["unsupported"]
    for r in auto["images"][:6]:
        assert r["confidence"]["strategy"] == auto["sfm"]["strategy"] == "incremental"
        assert set(r["confidence"]["checks"]) == set(r["sfm"]["incremental"]["checks"])
        assert all(r["sfm"]["incremental"]["checks"].values())
    assert auto["images"][6]["confidence"] == {"level": "unsupported"}
    assert auto["options"]["unsupported"] == "drop"
    _, rays = fox_runs["rays_drop"]
    assert levels(rays) == ["refined"] * 6 + ["unsupported"]
    refined = {r["name"]: r for r in rays["images"][:6]}
    reference = refined[rays["refinement"]["reference"]]
    assert reference["source"] == "rays" and reference["confidence"]["reference"] is True
    for r in refined.values():
        c = r["confidence"]
        assert c["anchored"] is True and 0 < c["inliers_to_fixed"] <= r["observations"]
        if r is not reference:
            assert r["source"] == "rays+ba" and c["inliers_to_fixed"] == r["refinement"]["inliers_to_fixed"]
    assert rays["images"][6]["source"] == "rays" and not rays["images"][6]["written"]
    validate_outputs(fox_runs["rays_drop"][0], [*FOX6, OTHER])


def read_model(out: Path) -> dict[str, tuple]:
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    return {im.name: (im.cam_from_world().matrix(), rec.cameras[im.camera_id].model.name,
                      list(rec.cameras[im.camera_id].params), rec.cameras[im.camera_id].width)
            for im in rec.images.values()}


def test_drop_removes_exactly_the_unsupported_images(fox_runs):
    (keep, keep_report), (drop, drop_report) = fox_runs["auto_keep"], fox_runs["auto_drop"]
    validate_outputs(keep, [*FOX6, OTHER])
    validate_outputs(drop, [*FOX6, OTHER])
    assert [r["written"] for r in keep_report["images"]] == [True] * 7
    assert [r["written"] for r in drop_report["images"]] == [True] * 6 + [False]
    # transforms.json: the same frames, less the unsupported one
    frames = {m: json.loads((out / "transforms.json").read_text())
              for m, out in (("keep", keep), ("drop", drop))}
    kept = [f for f in frames["keep"]["frames"] if f["file_path"] != f"images/{OTHER}"]
    assert len(kept) == 6 and frames["drop"]["frames"] == kept
    assert {k: v for k, v in frames["drop"].items() if k != "frames"} == \
        {k: v for k, v in frames["keep"].items() if k != "frames"}
    # sparse/0 read back: the same images, poses and cameras, less the unsupported one
    model_keep, model_drop = read_model(keep), read_model(drop)
    assert sorted(model_keep) == sorted([*FOX6, OTHER]) and sorted(model_drop) == FOX6
    for name in FOX6:
        (pose_k, *cam_k), (pose_d, *cam_d) = model_keep[name], model_drop[name]
        assert np.allclose(pose_k, pose_d, atol=1e-9) and cam_k[0] == cam_d[0] and cam_k[2] == cam_d[2]
        assert np.allclose(cam_k[1], cam_d[1], atol=1e-9)
    # images/: the same copies, less the unsupported one
    assert sorted(p.name for p in (drop / "images").iterdir()) == FOX6
    for name in FOX6:
        assert (drop / "images" / name).read_bytes() == (keep / "images" / name).read_bytes()
    # the noise image sees no point: the points are the same (ply and model agree)
    pts_k, _ = read_ply(keep / "points3D.ply")
    pts_d, _ = read_ply(drop / "points3D.ply")
    assert np.allclose(pts_k, pts_d) and len(pts_d) == drop_report["points"] > 0
    # report.json keeps every image, with the same pose
    assert [r["name"] for r in drop_report["images"]] == [r["name"] for r in keep_report["images"]]
    assert np.allclose(drop_report["images"][6]["R"], keep_report["images"][6]["R"])


def test_transforms_json_has_instant_ngp_and_nerfstudio_keys(fox_runs):
    """transforms.json of a run, read with instant-ngp's key names: ``aabb`` [[min x, y, z], [max x, y, z]]
    is the 2-98 % box of the sparse points, ``aabb_scale`` the smallest power of two whose cube (about
    the box's centre, in instant-ngp's unit-cube coordinates) holds every camera; ``applied_transform`` is
    nerfstudio's 3 x 4 key, identity (the poses are in rayinit's world); nerfstudio's format still loads."""
    out, report = fox_runs["auto_drop"]
    meta = json.loads((out / "transforms.json").read_text())
    assert np.asarray(meta["applied_transform"]).shape == (3, 4)
    assert np.array_equal(meta["applied_transform"], np.eye(4)[:3])
    lo, hi = np.asarray(meta["aabb"], dtype=float)
    points, _ = read_ply(out / meta["ply_file_path"])
    assert np.allclose(lo, np.percentile(points, 2, axis=0))
    assert np.allclose(hi, np.percentile(points, 98, axis=0))
    scale = meta["aabb_scale"]
    assert isinstance(scale, int) and 1 <= scale <= 128 and scale & (scale - 1) == 0
    # instant-ngp (src/nerf_loader.cu): the box's longest side becomes 1, its centre 0.5
    unit = 1 / np.max(hi - lo)
    centres = np.array([f["transform_matrix"] for f in meta["frames"]])[:, :3, 3]
    in_cube = np.abs((centres - (lo + hi) / 2) * unit)
    assert np.all(in_cube <= scale / 2) and (scale == 1 or np.any(in_cube > scale / 4))
    scene = read_scene(out / "transforms.json")  # rayinit's nerfstudio reader: the keys are kept aside
    assert set(scene.extra["transforms"]) == {"applied_transform", "aabb", "aabb_scale"}
    assert len(scene) == sum(r["written"] for r in report["images"])


def test_instant_ngp_region_from_the_cameras_alone():
    """Without points the box is the camera centres'; a single camera gets a unit box around it."""
    from rayinit.stages.export import ngp_region

    centres = np.array([[0.0, 0, 0], [2.0, 0, 0], [0, 1.0, 0]])
    region = ngp_region(None, centres)
    assert region == {"aabb": [[0.0, 0.0, 0.0], [2.0, 1.0, 0.0]], "aabb_scale": 1}
    one = ngp_region(np.zeros((0, 3)), centres[1:2])
    assert one == {"aabb": [[1.5, -0.5, -0.5], [2.5, 0.5, 0.5]], "aabb_scale": 1}
    far = ngp_region(np.random.default_rng(0).normal(size=(200, 3)) * 0.1, np.array([[5.0, 0, 0]]))
    assert far["aabb_scale"] == 32


def test_summary_says_how_many_poses_are_guesses(fox_runs):
    (_, keep), (_, drop) = fox_runs["auto_keep"], fox_runs["auto_drop"]
    assert "1 unsupported guess, left out;" in run.summary_line(drop, "out")
    assert "1 unsupported guess, written (--unsupported keep);" in run.summary_line(keep, "out")
    table = run.summary_table(drop).splitlines()
    assert "confidence" in table[0]
    assert "sfm: SfM incremental, checked" in table[1]
    assert "unsupported" in table[7] and "(left out)" in table[7]
    html = (fox_runs["auto_drop"][0] / "cameras.html").read_text()
    assert '"name":"SfM, checked: 6"' in html and '"name":"unsupported guess: 1 (1 left out)"' in html


def test_every_pose_a_guess_is_written_with_a_loud_warning_and_exit_3(tmp_path, tiny_model, capsys):
    """--mode rays on unrelated images: nothing supports any pose; drop writes them all (so that a person
    can look), says so and exits 3 (confidence.NO_SUPPORT), which a script can tell from success."""
    d = noise_folder(tmp_path)
    out = tmp_path / "out"
    argv = ["run", str(d), "-o", str(out), "--mode", "rays", "--model", str(tiny_model)]
    assert cli.main(argv) == confidence.NO_SUPPORT == 3
    captured = capsys.readouterr()
    assert "NO pose is supported by the images: all 3 are unsupported learned guesses" in captured.err
    assert captured.err.strip().splitlines()[-1] == (
        f"rayinit run: no pose is supported by the images (exit code 3): {out} holds learned guesses to "
        "look at, not to train on")
    assert "; 3 unsupported guesses, written: no pose is supported;" in captured.out
    report = validate_outputs(out, ["n0.png", "n1.png", "n2.png"])
    assert levels(report) == ["unsupported"] * 3 and all(r["written"] for r in report["images"])
    with pytest.raises(ValueError, match="--unsupported must be one of drop, keep"):
        run.main(d, tmp_path / "x", mode="rays", unsupported="maybe")
    assert not (tmp_path / "x").exists()


def test_unanchored_group_on_real_photos(tmp_path):
    """Two groups of fox views that share no point (0018-0021 and 0073-0076, far apart on the capture),
    --mode rays with an oracle prediction: bundle adjustment refines both groups, but only the group of
    the reference image is anchored; the other is fitted back onto the prediction. It is ``unanchored``,
    left out by drop (its placement is the guess's) and kept by keep."""
    base = SHARED / "fox"
    if not base.is_dir():
        pytest.skip(f"shared data not found at {SHARED}")
    names = ["0018.jpg", "0019.jpg", "0021.jpg", "0073.jpg", "0074.jpg", "0076.jpg"]
    d = tmp_path / "in"
    d.mkdir()
    for name in names:
        (d / name).symlink_to(base / "images" / name)
    gt = read_scene(base / "transforms.json")
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(fallback, "predict", oracle(gt, deg=5.0))
        report = run.main(d, tmp_path / "out", mode="rays", guidance="off", conf=FAST_ONE_THREAD)
    assert levels(report) == ["refined"] * 3 + ["unanchored"] * 3
    assert [r["refinement"]["reason"] for r in report["images"][3:]] == ["fitted back"] * 3
    assert [r["source"] for r in report["images"][3:]] == ["rays+ba"] * 3
    assert [r["written"] for r in report["images"]] == [True] * 3 + [False] * 3
    assert "3 unanchored poses, left out;" in run.summary_line(report, "out")
    html = (tmp_path / "out" / "cameras.html").read_text()
    assert '"name":"BA group not anchored: 3 (3 left out)"' in html
    validate_outputs(tmp_path / "out", names)


def test_unanchored_group_is_its_own_level_left_out_by_drop():
    """Images bundle-adjusted together but linked to no fixed image ("fitted back" onto the prediction)
    are ``unanchored``, not ``refined``: drop leaves them out, and they are drawn in their own colour."""
    sol = Solution.empty(4)
    sol.sources = ["sfm", "rays+ba", "rays+ba", "rays+ba"]
    sol.info["refine"] = {"images": {
        "b": {"accepted": True, "reason": "anchored", "inliers_to_fixed": 50},
        "c": {"accepted": True, "reason": "fitted back", "inliers_to_fixed": 0},
        "d": {"accepted": True, "reason": "fitted back", "inliers_to_fixed": 3}}}
    got = confidence.assess(sol, list("abcd"))
    assert [c.level for c in got] == ["sfm", "refined", "unanchored", "unanchored"]
    assert got[1].record() == {"level": "refined", "inliers_to_fixed": 50, "anchored": True}
    assert got[3].record() == {"level": "unanchored", "inliers_to_fixed": 3, "anchored": False}
    assert confidence.written(got, "drop").tolist() == [True, True, False, False]
    assert confidence.written(got, "keep").tolist() == [True] * 4
    assert confidence.written(got[2:], "drop").tolist() == [True, True]  # nothing supported: all written
    assert confidence.describe(got[2]) == "BA group, not anchored"
    assert len(set(confidence.COLORS.values())) == len(confidence.LEVELS) == len(confidence.LABELS)
    assert confidence.supported(["sfm", "refined", "guided", "unanchored", "unsupported", None]).tolist() == \
        [True, True, True, False, False, False]


def test_written_and_guided_evidence():
    """The rule of ``written``; the guided level appears only where its evidence is passed."""
    sol = Solution.empty(4)
    sol.sources = ["sfm", "rays", "rays", "none"]
    assert [c and c.level for c in confidence.assess(sol, list("abcd"))] == ["sfm", "unsupported",
                                                                             "unsupported", None]
    sol.info["guided"] = {"b": {"energy": 0.25, "matches": 40}}
    got = confidence.assess(sol, list("abcd"))
    assert got[1].record() == {"level": "guided", "energy": 0.25, "matches": 40}
    assert got[2].level == "unsupported"
    assert confidence.written(got, "drop").tolist() == [True, True, False, False]
    assert confidence.written(got, "keep").tolist() == [True, True, True, False]
    none = [confidence.Confidence("unsupported"), None]
    assert confidence.written(none, "drop").tolist() == [True, False]
    with pytest.raises(ValueError, match="--unsupported must be one of drop, keep"):
        confidence.written(got, "maybe")


def test_guided_level_from_the_matches(tmp_path):
    """--mode rays --no-refine with guidance: fox views whose (known) poses the matches support within
    2 px are ``guided``, with their inlier count; a view turned by 10 deg (about the image's vertical axis:
    many matches stay on their horizontal epipolar lines, but not most) and the noise image are not;
    --guidance off uses no matches, so every pose is an unsupported guess."""
    d = fox_and_other(tmp_path)
    gt = read_scene(SHARED / "fox" / "transforms.json")
    gt = gt.subset([gt.names.index(n) for n in FOX6])

    def predict(image_set, *args):  # the known fox poses, view 5 turned by 10 deg; noise at view 0's
        cams = gt.cameras.subset([gt.names.index(n) for n in image_set.names[:6]])
        R, c, K = cams.R.copy(), cams.centers.copy(), cams.K.copy()
        R[5] = Rotation.from_rotvec([0.0, np.radians(10.0), 0.0]).as_matrix() @ R[5]
        R, c, K = (np.concatenate([x, x[:1]]) for x in (R, c, K))
        for i, im in enumerate(image_set):
            K[i, 0] /= im.scale[0]
            K[i, 1] /= im.scale[1]
        return [{"R": R, "t": world_to_camera_from_centers(R, c), "K": K, "score": 0.0, "rays": None}]

    reports = {}
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(fallback, "predict", predict)
        for guidance in ("final", "off"):
            reports[guidance] = run.main(d, tmp_path / guidance, mode="rays", refine_poses=False,
                                         guidance=guidance, unsupported="keep", conf=FAST_ONE_THREAD)
    guided = reports["final"]
    assert levels(guided) == ["guided"] * 5 + ["unsupported"] * 2
    assert all(r["confidence"]["matches"] >= 30 for r in guided["images"][:5])
    share = guided["prediction"]["guidance"]["inlier_share"]
    assert min(share[name] for name in FOX6[:5]) > 0.7 and share[FOX6[5]] < 0.5 and share.get(OTHER, 0) < 0.5
    assert "guidance" not in reports["off"]["prediction"]
    assert levels(reports["off"]) == ["unsupported"] * 7
