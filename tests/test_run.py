"""``rayinit run`` end to end: outputs, bad input, atomicity, the ray path (tiny test model) and the SfM
fallback (an oracle prediction built from known poses, so the test checks the pipeline, not a model)."""

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from PIL import Image, ImageOps
from scipy.spatial.transform import Rotation

from rayinit import cli, drawing, plots, run
from rayinit.conventions import apply_similarity, camera_centers, world_to_camera_from_centers
from rayinit.data.synthetic import synthesize
from rayinit.io import read_ply, read_scene, read_transforms
from rayinit.metrics import evaluate_cameras, rotation_angle_deg
from rayinit.stages import export, fallback, refine
from rayinit.stages.export import confidence

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
FOX6 = ["0014.jpg", "0018.jpg", "0019.jpg", "0021.jpg", "0022.jpg", "0025.jpg"]
HEAD3 = ["DSC_0010.jpg", "DSC_0030.jpg", "DSC_0050.jpg"]
SOURCES = {"sfm", "rays", "rays+ba"}


def need_shared(scene: str) -> Path:
    if not (SHARED / scene).is_dir():
        pytest.skip(f"shared data not found at {SHARED}")
    return SHARED / scene



def textured(w, h, seed):
    return np.random.default_rng(seed).integers(0, 255, (h, w, 3), dtype=np.uint8)


def noise_folder(tmp_path: Path, n: int = 3) -> Path:
    d = tmp_path / "noise"
    d.mkdir()
    for i in range(n):
        Image.fromarray(textured(160, 120, i)).save(d / f"n{i}.png")
    return d


def synthetic_folder(tmp_path: Path, n: int = 5, seed: int = 4, size: int = 256):
    views = synthesize(seed, n, size)
    d = tmp_path / "synth"
    d.mkdir(parents=True)
    for i, im in enumerate(views.images):
        Image.fromarray(im).save(d / f"view_{i:02d}.png")
    return d, views


LEVELS = {"sfm": {"sfm"}, "rays+ba": {"refined", "unanchored"}, "rays": {"refined", "unsupported"}}


def validate_outputs(out: Path, names: list[str]) -> dict:
    """Every output exists, is readable by its reader and agrees with the others; ``names`` are the posed
    images, of which the outputs hold those the report marks written (all but the unsupported guesses and
    unanchored poses with --unsupported drop, unless every pose is one)."""
    for f in ("transforms.json", "report.json", "cameras.png", "cameras.html", "sparse/0/cameras.bin",
              "sparse/0/images.bin", "sparse/0/points3D.bin"):
        assert (out / f).is_file(), f
    report = json.loads((out / "report.json").read_text())
    posed = [r for r in report["images"] if r["source"] != "none"]
    assert [r["name"] for r in posed] == names
    assert all(r["source"] in SOURCES and r["confidence"]["level"] in LEVELS[r["source"]] for r in posed)
    guess = [r["confidence"]["level"] in ("unanchored", "unsupported") for r in posed]
    drop = report["options"]["unsupported"] == "drop" and not all(guess)
    assert [r["written"] for r in posed] == [not (drop and g) for g in guess]
    posed = [r for r in posed if r["written"]]
    names = [r["name"] for r in posed]
    for r in posed:
        assert np.asarray(r["R"]).shape == (3, 3) and np.asarray(r["K"]).shape == (3, 3)
        assert r["observations"] >= 0 and (r["reprojection_error_px"] is None) == (r["observations"] == 0)
    assert set(report["versions"]) >= {"rayinit", "pycolmap", "torch"}
    assert "total_before_export" in report["timings"]
    meta = json.loads((out / "transforms.json").read_text())
    assert [f["file_path"] for f in meta["frames"]] == [f"images/{n}" for n in names]
    scene = read_transforms(out / "transforms.json")
    assert all(p.is_file() for p in scene.images)
    for p, (w, h) in zip(scene.images, scene.cameras.sizes, strict=True):
        with Image.open(p) as img:
            assert ImageOps.exif_transpose(img).size == img.size == (w, h)  # upright, no EXIF rotation left
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    assert rec.num_reg_images() == len(names)
    by_name = {im.name: im for im in rec.images.values()}
    cameras: dict[int, set[int]] = {}  # report.json's camera group -> COLMAP camera ids of its images
    for r in posed:
        cameras.setdefault(r["camera"], set()).add(by_name[r["name"]].camera_id)
    assert all(len(ids) == 1 for ids in cameras.values()), cameras  # one camera per group
    assert rec.num_cameras() == len(set().union(*cameras.values()))
    for i, name in enumerate(names):
        pose = by_name[name].cam_from_world().matrix()
        assert np.allclose(pose[:, :3], scene.cameras.R[i], atol=1e-6)
        assert np.allclose(pose[:, 3], scene.cameras.t[i], atol=1e-6)
        assert np.allclose(np.asarray(posed[i]["K"]), scene.cameras.K[i], atol=1e-6)
    assert rec.num_points3D() == report["points"]
    if report["points"]:
        pts, cols = read_ply(out / "points3D.ply")
        assert len(pts) == report["points"] and meta["ply_file_path"] == "points3D.ply"
    else:
        assert not (out / "points3D.ply").exists() and "ply_file_path" not in meta
    html = (out / "cameras.html").read_text()
    assert "plotly" in html.lower() and len(html) > 1_000_000  # the JavaScript is embedded
    assert not re.search(r"<script[^>]*\ssrc=", html)  # nothing loaded from the network
    figure = json.loads(re.search(r"const figure = (.*?);\nPlotly\.newPlot", html, re.S).group(1))
    frustums = [t for t in figure["data"] if t["mode"] == "lines"]
    posed = int(re.search(r"(\d+) of \d+ images posed", figure["layout"]["title"]["text"]).group(1))
    assert sum(len(t["x"]) for t in frustums) == 14 * posed  # 13 corners and a gap per camera
    assert f"{len(rec.images)} written" in figure["layout"]["title"]["text"]
    with Image.open(out / "cameras.png") as png:
        assert png.size == (1700, 900)
    return report


def oracle(gt, deg: float = 5.0, seed: int = 0):
    """A stand-in for the learned prediction: the known cameras in another world, rotations perturbed."""
    s, Q, T = 0.7, Rotation.random(random_state=seed).as_matrix(), np.array([1.0, -2.0, 0.5])

    def predict(image_set, model="default", method="diffusion", samples=1, device="cpu", seed=0, steps=None,
                matches=None, guidance="off"):  # guidance ignored: the poses are the oracle's
        idx = [gt.names.index(n) for n in image_set.names]
        cams = gt.cameras.subset(idx)
        rng = np.random.default_rng(seed)
        rotvec = rng.normal(size=(len(idx), 3)) * np.radians(deg) / np.sqrt(3)
        noise = Rotation.from_rotvec(rotvec).as_matrix()
        R, t = apply_similarity(noise @ cams.R, world_to_camera_from_centers(noise @ cams.R, cams.centers),
                                s, Q, T)
        K = cams.K.copy()
        for i, im in enumerate(image_set):
            K[i, 0] /= im.scale[0]
            K[i, 1] /= im.scale[1]
        return [{"R": R, "t": t, "K": K, "score": 0.0, "rays": None}]

    return predict


# ----------------------------------------------------------------------------------------------------
# the command line


def test_help_explains_the_options():
    out = subprocess.run([sys.executable, "-m", "rayinit.cli", "run", "--help"], capture_output=True,
                         text=True)
    assert out.returncode == 0
    for word in ("--mode", "auto", "rays", "sfm", "--refine", "--no-refine", "--bboxes", "--masks", "--model",
                 "--method", "--samples", "--device", "--seed", "--text", "--overwrite", "--unsupported",
                 "transforms.json"):
        assert word in out.stdout


@pytest.mark.parametrize("case, message", [
    ("missing", "does not exist"), ("empty", "holds no images"), ("one", "holds one image"),
    ("bboxes", "has 2 boxes but the folder has 3 images"), ("exists", "already exists"),
    ("inside", "is the image folder, holds it"),
])
def test_bad_input_fails_with_one_line_and_touches_nothing(tmp_path, capsys, case, message):
    d = tmp_path / "in"
    out = tmp_path / "out"
    argv = ["run", str(d), "-o", str(out), "--mode", "rays", "--no-refine"]
    if case != "missing":
        d.mkdir()
    if case == "one":
        Image.fromarray(textured(64, 48, 0)).save(d / "a.png")
    if case == "inside":
        d = out / "photos"
        d.mkdir(parents=True)
        argv = ["run", str(d), "-o", str(out), "--overwrite"]
    if case in ("bboxes", "exists", "inside"):
        for i in range(3):
            Image.fromarray(textured(64, 48, i)).save(d / f"a{i}.png")
    if case == "bboxes":
        (tmp_path / "b.json").write_text(json.dumps([[0, 0, 5, 5]] * 2))
        argv += ["--bboxes", str(tmp_path / "b.json")]
    if case == "exists":
        out.mkdir()
        (out / "keep.txt").write_text("mine")
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("rayinit run: error:") and message in err[0]
    if case == "exists":
        assert [p.name for p in out.iterdir()] == ["keep.txt"]
    elif case == "inside":
        assert sorted(p.name for p in d.iterdir()) == ["a0.png", "a1.png", "a2.png"]
    else:
        assert not out.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".out")]


def test_a_failure_leaves_nothing_half_written(tmp_path, tiny_model, monkeypatch, capsys):
    d, _ = synthetic_folder(tmp_path, n=3, size=128)
    out = tmp_path / "out"
    out.mkdir()
    (out / "old.txt").write_text("previous run")

    def boom(*args, **kwargs):
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(plots, "cameras_html", boom)
    argv = ["run", str(d), "-o", str(out), "--mode", "rays", "--no-refine", "--model", str(tiny_model),
            "--overwrite"]
    assert cli.main(argv) == 1
    assert "disk on fire" in capsys.readouterr().err
    assert [p.name for p in out.iterdir()] == ["old.txt"]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".out")]


# ----------------------------------------------------------------------------------------------------
# the ray path


def test_rays_mode_on_a_synthetic_scene(tmp_path, tiny_model, capsys):
    """Rays mode with a tiny model, 2 samples, refinement on, --text: valid outputs and the metrics run
    against the rendered cameras (structure, not accuracy: the model is untrained)."""
    d, views = synthetic_folder(tmp_path)
    out = tmp_path / "out"
    argv = ["run", str(d), "-o", str(out), "--mode", "rays", "--model", str(tiny_model), "--samples", "2",
            "--text", "--seed", "3"]
    finished = (0, confidence.NO_SUPPORT)  # 3: done, but the untrained model's poses have no support
    assert cli.main(argv) in finished
    stdout = capsys.readouterr().out
    assert "source" in stdout and "view_00.png" in stdout and "outputs in" in stdout
    names = [f"view_{i:02d}.png" for i in range(5)]
    report = validate_outputs(out, names)
    assert report["mode"] == "rays" and "sfm" not in report["timings"]
    assert report["prediction"]["samples"] == 2 and report["prediction"]["chosen"] in (0, 1)
    assert (out / "sparse" / "0" / "images.txt").is_file()
    scene = read_transforms(out / "transforms.json")
    m = evaluate_cameras(scene.cameras.R, scene.cameras.t, views.cameras.R, views.cameras.t)
    assert 0.0 <= m["rot@15"] <= 1.0 and m["n_valid"] == 5
    # --overwrite replaces the folder; without it the run refuses
    assert cli.main(argv) == 2
    assert cli.main(argv + ["--overwrite", "--no-refine", "--samples", "1"]) in finished
    assert json.loads((out / "report.json").read_text())["options"]["refine"] is False


def test_no_matches_at_all(tmp_path, tiny_model):
    """Unrelated noise images: --mode sfm fails clearly; auto falls back to the prediction, no points."""
    d = noise_folder(tmp_path)
    with pytest.raises(run.RunError, match="SfM built no usable model"):
        run.main(d, tmp_path / "sfm_out", mode="sfm", conf="fast")
    report = run.main(d, tmp_path / "out", mode="auto", model=str(tiny_model), conf="fast")
    assert [r["source"] for r in report["images"]] == ["rays"] * 3 and report["points"] == 0
    validate_outputs(tmp_path / "out", ["n0.png", "n1.png", "n2.png"])


def exif_jpeg(path, array, orientation):
    img = Image.fromarray(array)
    exif = img.getexif()
    exif[0x0112] = orientation
    img.save(path, exif=exif.tobytes(), quality=95)


def test_messy_folder(tmp_path, tiny_model):
    """EXIF-rotated, grayscale, RGBA, a large image, a corrupt file and a duplicate in one folder."""
    d = tmp_path / "in"
    d.mkdir()
    exif_jpeg(d / "a_rotated.jpg", textured(300, 200, 0), 6)
    Image.fromarray(textured(240, 180, 1)[..., 0]).save(d / "b_gray.png")
    rgba = np.concatenate([textured(240, 180, 2), np.full((180, 240, 1), 128, np.uint8)], axis=2)
    Image.fromarray(rgba).save(d / "c_rgba.png")
    Image.fromarray(textured(2400, 1800, 3)).save(d / "d_large.jpg", quality=70)
    (d / "e_corrupt.jpg").write_bytes(b"\xff\xd8\xff not really")
    (d / "f_duplicate.png").write_bytes((d / "b_gray.png").read_bytes())
    report = run.main(d, tmp_path / "out", mode="rays", refine_poses=False, model=str(tiny_model))
    names = ["a_rotated.jpg", "b_gray.png", "c_rgba.png", "d_large.jpg"]
    validate_outputs(tmp_path / "out", names)
    assert {s["name"]: s["reason"].split(" ")[0] for s in report["skipped"]} == {
        "e_corrupt.jpg": "unreadable", "f_duplicate.png": "identical"}
    recs = {r["name"]: r for r in report["images"]}
    assert (recs["a_rotated.jpg"]["width"], recs["a_rotated.jpg"]["height"]) == (200, 300)
    assert recs["a_rotated.jpg"]["exif_orientation"] == 6
    assert recs["d_large.jpg"]["processed_at"] == [1600, 1200]
    with Image.open(tmp_path / "out" / "images" / "a_rotated.jpg") as img:
        assert img.size == (200, 300) and img.getexif().get(0x0112) in (None, 1)
        with Image.open(d / "a_rotated.jpg") as src:
            up = np.asarray(ImageOps.exif_transpose(src), np.float64)
        diff = np.abs(np.asarray(img, np.float64) - up).mean()
        assert diff < 5  # re-encoded (quality 95) pixel noise; a wrong rotation would give ~85
    scene = read_transforms(tmp_path / "out" / "transforms.json")
    assert scene.cameras.sizes.tolist() == [[200, 300], [240, 180], [240, 180], [2400, 1800]]
    # K in original pixels: the large image's intrinsics are the processing ones scaled by 1.5
    K_large = np.asarray(recs["d_large.jpg"]["K"])
    assert np.isclose(K_large[0, 2] / 1.5, K_large[0, 2] / 2400 * 1600)


def test_inthewild_rays_mode_with_bboxes(tmp_path, tiny_model):
    base = need_shared("inthewild") / "robot"
    report = run.main(base / "images", tmp_path / "out", mode="rays", bboxes=base / "bboxes.json",
                      model=str(tiny_model))
    names = sorted(p.name for p in (base / "images").iterdir())
    validate_outputs(tmp_path / "out", names)
    assert report["options"]["bboxes"].endswith("bboxes.json")


def test_inthewild_auto_mode_with_masks_and_exif(tmp_path, tiny_model):
    """espresso: 7 phone photos, one EXIF-rotated, masks stored like the files: auto mode output is valid
    whatever SfM registers (partly, here)."""
    base = need_shared("inthewild") / "espresso"
    report = run.main(base / "images", tmp_path / "out", mode="auto", masks=base / "masks",
                      model=str(tiny_model))
    names = sorted(p.name for p in (base / "images").iterdir())
    validate_outputs(tmp_path / "out", names)
    rotated = [r for r in report["images"] if r.get("exif_orientation")]
    assert len(rotated) == 1 and (rotated[0]["width"], rotated[0]["height"]) == (800, 600)


@pytest.mark.slow
def test_inthewild_all_scenes_both_modes(tmp_path, tiny_model):
    base = need_shared("inthewild")
    for scene in ("espresso", "human-toy", "robot"):
        names = sorted(p.name for p in (base / scene / "images").iterdir())
        for mode in ("rays", "auto"):
            out = tmp_path / f"{scene}_{mode}"
            run.main(base / scene / "images", out, mode=mode, bboxes=base / scene / "bboxes.json",
                     model=str(tiny_model))
            validate_outputs(out, names)


# ----------------------------------------------------------------------------------------------------
# the SfM fallback, with an oracle prediction


def test_fallback_when_sfm_fails(tmp_path, monkeypatch):
    """3 wide-baseline turntable views: SfM on SIFT gives nothing trusted, so every pose is the
    prediction's (here the known cameras + 5 deg noise); the output is in the prediction's world and as
    accurate as it. (XFeat + LighterGlue matches pose this triple, wrongly: README, "Which features".)"""
    base = need_shared("ethiopian_head")
    d = tmp_path / "in"
    d.mkdir()
    for name in HEAD3:
        (d / name).symlink_to(base / "images" / name)
    gt = read_scene(base)
    monkeypatch.setattr(fallback, "predict", oracle(gt, deg=5.0))
    report = run.main(d, tmp_path / "out", mode="auto", features="sift")
    assert report["sfm"]["registered"] == 0
    assert {r["source"] for r in report["images"]} <= {"rays", "rays+ba"}
    out = read_transforms(tmp_path / "out" / "transforms.json")
    g = gt.subset([gt.names.index(n) for n in out.names]).cameras
    m = evaluate_cameras(out.cameras.R, out.cameras.t, g.R, g.t)
    assert m["rot@15"] == 1.0


def test_partial_registration_places_the_rest_by_similarity(tmp_path, monkeypatch):
    """6 fox views + 1 unrelated image: SfM registers the fox views (kept as they are), the unrelated image
    is placed from the (oracle) prediction through the similarity fitted on the 6 common views. Without
    a model the run says how to proceed, before it starts."""
    base = need_shared("fox")
    d = tmp_path / "in"
    d.mkdir()
    for name in FOX6:
        (d / name).symlink_to(base / "images" / name)
    Image.fromarray(textured(540, 960, 9)).save(d / "zz_other.png")
    gt = read_scene(base / "transforms.json")
    # the unrelated image's "true" pose: camera 0014 turned 30 deg about its y axis, moved sideways
    i0 = gt.names.index("0014.jpg")
    R_x = Rotation.from_rotvec([0, np.radians(30), 0]).as_matrix() @ gt.cameras.R[i0]
    c_x = gt.cameras.centers[i0] + np.array([0.3, 0.0, 0.1])
    gt.images.append(d / "zz_other.png")
    gt.cameras.R = np.concatenate([gt.cameras.R, R_x[None]])
    gt.cameras.t = np.concatenate([gt.cameras.t, world_to_camera_from_centers(R_x, c_x)])
    gt.cameras.K = np.concatenate([gt.cameras.K, gt.cameras.K[i0:i0 + 1]])
    gt.cameras.sizes = np.concatenate([gt.cameras.sizes, gt.cameras.sizes[i0:i0 + 1]])
    gt.cameras.dist = np.concatenate([gt.cameras.dist, gt.cameras.dist[i0:i0 + 1]])
    gt.cameras.models = [*gt.cameras.models, gt.cameras.models[i0]]
    with pytest.raises(FileNotFoundError, match="missing.safetensors.*--mode sfm"):  # before any stage
        run.main(d, tmp_path / "nomodel", mode="auto", model=str(tmp_path / "missing.safetensors"),
                 conf="fast")
    assert not (tmp_path / "nomodel").exists()
    sfm_only = run.main(d, tmp_path / "sfm_only", mode="sfm", conf="fast")  # leaves the image out
    assert [r["source"] for r in sfm_only["images"]] == ["sfm"] * 6 + ["none"]
    validate_outputs(tmp_path / "sfm_only", FOX6)
    monkeypatch.setattr(fallback, "predict", oracle(gt, deg=0.0))
    report = run.main(d, tmp_path / "out", mode="auto", unsupported="keep", conf="fast")
    assert [r["source"] for r in report["images"]] == ["sfm"] * 6 + ["rays"]
    assert report["alignment"]["method"] == "rotations"  # a short arc: centres nearly on a line
    assert report["alignment"]["common_images"] == 6
    validate_outputs(tmp_path / "out", [*FOX6, "zz_other.png"])
    out = read_transforms(tmp_path / "out" / "transforms.json")
    g = gt.subset([gt.names.index(n) for n in out.names]).cameras
    # the placed camera's rotation relative to every SfM camera is the true one (SfM error ~0.3 deg)
    R_out, R_gt = out.cameras.R, g.R
    for j in range(6):
        rel = (R_out[6] @ R_out[j].T).T @ (R_gt[6] @ R_gt[j].T)
        assert rotation_angle_deg(rel) < 0.75
    m = evaluate_cameras(out.cameras.R, out.cameras.t, g.R, g.t)
    assert m["cc@0.05"] == 1.0
    assert np.linalg.norm(camera_centers(out.cameras.R, out.cameras.t)[6]) > 0  # placed, not at the origin


# ----------------------------------------------------------------------------------------------------
# with the shipped model (skipped until rayinit/weights/default.safetensors exists)


def default_model() -> Path:
    from rayinit.models.loading import WEIGHTS_DIR

    path = WEIGHTS_DIR / "default.safetensors"
    if not path.is_file():
        pytest.skip(f"the shipped model {path} is not there yet")
    return path


@pytest.mark.slow
def test_default_model_rays_mode_on_synthetic_scenes(tmp_path):
    """Rays mode with the shipped model on rendered scenes: valid outputs; the accuracy is printed (the
    model's own tests judge it)."""
    default_model()
    for seed in (11, 12):
        d, views = synthetic_folder(tmp_path / str(seed), n=6, seed=seed, size=224)
        out = tmp_path / str(seed) / "out"
        run.main(d, out, mode="rays", bboxes=None)
        validate_outputs(out, [f"view_{i:02d}.png" for i in range(6)])
        scene = read_transforms(out / "transforms.json")  # the written images (--unsupported drop)
        ids = [int(Path(name).stem.removeprefix("view_")) for name in scene.names]
        gt = views.cameras.subset(ids)
        m = evaluate_cameras(scene.cameras.R, scene.cameras.t, gt.R, gt.t)
        print(f"synthetic seed {seed}: {len(ids)} written, rot@15 {m['rot@15']:.2f}, "
              f"cc@0.1 {m['cc@0.1']:.2f}")


@pytest.mark.slow
def test_default_model_on_inthewild(tmp_path):
    default_model()
    base = need_shared("inthewild")
    for scene in ("espresso", "robot"):
        names = sorted(p.name for p in (base / scene / "images").iterdir())
        for mode in ("rays", "auto"):
            out = tmp_path / f"{scene}_{mode}"
            run.main(base / scene / "images", out, mode=mode, bboxes=base / scene / "bboxes.json", samples=2)
            validate_outputs(out, names)


def wrong_prediction(good, start: bool):
    """A ``run.predict`` whose guided cameras are random rotations at the true centres in reverse order;
    with ``start``, the cameras before the final pass ("start") are the known ones of ``good``."""

    def predict(image_set, *args):
        pred = good(image_set)[0]
        centers = -np.einsum("nji,nj->ni", pred["R"], pred["t"])[::-1]
        R = Rotation.random(len(centers), random_state=1).as_matrix()
        wrong = {**pred, "R": R, "t": world_to_camera_from_centers(R, centers), "energy": 1.0}
        return [{**wrong, "start": {"R": pred["R"], "t": pred["t"]}} if start else wrong]

    return predict


@pytest.mark.parametrize("start", [True, False])
def test_guided_refinement_keeps_the_start_that_fits_the_matches(tmp_path, monkeypatch, start):
    """--mode rays with guidance: the guided cameras (here wrong), the cameras before the final pass (with
    ``start``: the known fox poses) and the cameras chained from the strong pairs' relative poses
    (two-view) are all refined; the start stays unless another puts ``min_gain`` more matches on their
    epipolar lines after refinement, and the one kept is right."""
    base = need_shared("fox")
    d = tmp_path / "in"
    d.mkdir()
    for name in FOX6:
        (d / name).symlink_to(base / "images" / name)
    gt = read_scene(base / "transforms.json")
    monkeypatch.setattr(fallback, "predict", wrong_prediction(oracle(gt, deg=0.0), start))
    conf = {**run.confs["fast"], "matches": {**run.confs["fast"]["matches"], "num_threads": 1}}
    report = run.main(d, tmp_path / "out", mode="rays", guidance="final", conf=conf)
    fits = report["prediction"]["guidance"]["refined_from"]
    within = fits["matches_within_px"]
    assert set(within) == ({"guided", "start", "two-view"} if start else {"guided", "two-view"})
    assert fits["kept"] != "guided" and within[fits["kept"]] > max(within.values()) - fits["min_gain"]
    assert fits["kept"] == "start" or within[fits["kept"]] >= within.get("start", 0) + fits["min_gain"]
    assert within["two-view"] > within["guided"] and (not start or within["start"] > within["guided"])
    assert report["prediction"]["guidance"]["two_view"]["placed"] >= 5
    out = read_transforms(tmp_path / "out" / "transforms.json")
    g = gt.subset([gt.names.index(n) for n in out.names]).cameras
    assert evaluate_cameras(out.cameras.R, out.cameras.t, g.R, g.t)["rot@15"] == 1.0


def test_choose_start_needs_a_clear_gain_and_a_supported_image():
    """The first start (the unguided prediction) stays unless another has min_gain more matches on its
    epipolar lines and supports an image; ties go to the first."""
    backed = {"start": 0, "guided": 2, "two-view": 3}
    assert refine.choose_start({"start": 100, "guided": 129, "two-view": 90}, backed, 30) == "start"
    assert refine.choose_start({"start": 100, "guided": 130, "two-view": 90}, backed, 30) == "guided"
    assert refine.choose_start({"start": 100, "guided": 130, "two-view": 500}, backed, 30) == "two-view"
    assert refine.choose_start({"start": 9, "guided": 41, "two-view": 4}, {**backed, "guided": 0}, 30) == \
        "start"
    assert refine.choose_start({"guided": 50, "two-view": 50}, backed, 0) == "guided"


# ----------------------------------------------------------------------------------------------------
# EXIF focal prior


def test_a_wrong_exif_focal_is_tried_once_without(tmp_path, caplog):
    """Copies of 4 fox photos whose EXIF says FocalLengthIn35mmFilm = 77 mm (plausible, but the truth is
    about 26 mm): with that prior SfM poses none of them; rayinit tries once more with COLMAP's default
    (1.2 x the longer side), keeps the run that poses more, and says in report.json and the log which
    prior it used. The focal written is then near the true one, not 77 / 36 x the longer side. (A 2000 mm
    tag is refused by the EXIF reader itself: tests/test_intrinsics.py.)"""
    base = need_shared("fox")
    d = tmp_path / "in"
    d.mkdir()
    for name in FOX6[:4]:
        with Image.open(base / "images" / name) as img:
            exif = img.getexif()
            exif.get_ifd(0x8769)[0xA405] = 77
            img.save(d / name, quality=95, exif=exif.tobytes())
    caplog.set_level("INFO", logger="rayinit")
    report = run.main(d, tmp_path / "out", mode="sfm", conf="fast")
    assert report["sfm"]["focal_prior"] == {"used": "default", "retried": True, "posed_with_exif": 0,
                                            "posed_without_exif": 4}
    assert [r["source"] for r in report["images"]] == ["sfm"] * 4
    truth = read_scene(base / "transforms.json")
    K_true = truth.cameras.K[truth.names.index(FOX6[0])]
    assert abs(report["images"][0]["K"][0][0] / K_true[0, 0] - 1) < 0.1
    assert "focal prior: COLMAP's default, 1.2 x the longer side (the EXIF focal is ignored)" in caplog.text


# ----------------------------------------------------------------------------------------------------
# cameras.png


def fake_solution(n: int, tmp: Path) -> tuple:
    """``n`` posed images on a circle (portrait and landscape thumbnails, some long names) at every
    confidence level, with the longest evidence texts, for the picture alone."""
    from rayinit.image_set import ImageSet, InputImage
    from rayinit.solution import Solution

    tmp.mkdir(parents=True, exist_ok=True)
    images = []
    for i in range(n):
        w, h = (90, 160) if i % 3 else (160, 90)
        path = tmp / f"{i}.png"
        Image.fromarray(textured(w, h, i)).save(path)
        name = f"IMG_2024010{i}_123456_HDR_long_name.jpg" if i % 4 == 1 else f"{i:04d}.jpg"
        images.append(InputImage(name, path, (w, h), 1, path, (w, h), "RGB"))
    sol = Solution.empty(n)
    angle = np.linspace(0, 2 * np.pi, n, endpoint=False)
    for i in range(n):
        R = Rotation.from_euler("y", -angle[i] - np.pi / 2).as_matrix()
        sol.R[i], sol.t[i] = R, -R @ (3 * np.array([np.cos(angle[i]), 0, np.sin(angle[i])]))
        sol.K[i] = [[300, 0, images[i].size[0] / 2], [0, 300, images[i].size[1] / 2], [0, 0, 1]]
    sol.sources = [("sfm", "rays+ba", "rays+ba", "rays", "rays")[i % 5] for i in range(n)]
    names = [im.name for im in images]
    sol.info["refine"] = {"images": {names[i]: {"reason": "anchored" if i % 5 == 1 else "fitted back",
                                                "inliers_to_fixed": 1234}
                                     for i in range(n) if i % 5 in (1, 2)}}
    sol.info["sfm_checks"] = {names[i]: {"strategy": "incremental_fewview",
                                         "incremental_fewview": {"checks": {"points": True}}}
                              for i in range(n) if i % 5 == 0}
    sol.info["guided"] = {names[i]: {"energy": 0.00123, "matches": 123} for i in range(n) if i % 5 == 3}
    sol.errors[:] = 0.62
    write = np.array([i % 5 not in (2, 4) for i in range(n)])
    return sol, ImageSet(images, tmp, tmp), write


@pytest.mark.parametrize("n", [2, 24, 50])
def test_camera_captions_do_not_overlap(tmp_path, n):
    """cameras.png at 2, 24 and 50 images: no caption line's drawn extent (Pillow's metrics) overlaps
    another or leaves its cell; each starts with the image's index, says where it was left out and keeps
    its level's words, in type of at least 8 px."""
    sol, image_set, write = fake_solution(n, tmp_path)
    conf_all = confidence.assess(sol, image_set.names)
    cells = drawing.layout(plots.captions(sol, image_set, write, export.marks(conf_all)))
    boxes = [(k, b) for k, cell in enumerate(cells) for b in cell.caption_boxes()]
    for a, (k, box) in enumerate(boxes):
        cell = cells[k].box
        assert cell[0] <= box[0] and box[2] <= cell[2] and cell[1] <= box[1] and box[3] <= cell[3]
        assert not any(box[0] < o[2] and o[0] < box[2] and box[1] < o[3] and o[1] < box[3]
                       for _, o in boxes[a + 1:]), cells[k].lines
    for i, cell in enumerate(cells):
        text = " ".join(cell.lines)
        assert text.startswith(f"{i}: ") and cell.font_size >= 8
        assert ("left out" in text) == (not write[i])
    if n > 2:
        assert "BA group, not anchored" in " ".join(cells[2].lines)
    cams = export.original_cameras(sol, image_set, np.flatnonzero(sol.posed))
    conf = export.confs["default"]
    plots.cameras_png(tmp_path / "cameras.png", sol, image_set, cams, write, export.marks(conf_all),
                      conf["png_points"], conf["thumbnail"])
    with Image.open(tmp_path / "cameras.png") as png:
        assert png.size == (1700, 900)


def test_one_thread_gives_byte_identical_outputs(tmp_path):
    """``--threads 1`` twice on 4 fox views where SfM poses some and the learned fallback, guidance and
    refinement place the rest: transforms.json, the COLMAP model and the points are the same bytes."""
    shared = Path(__file__).resolve().parents[2] / "shared" / "data" / "fox"
    if not shared.is_dir():
        pytest.skip(f"shared data not found at {shared}")
    photos = tmp_path / "photos"
    photos.mkdir()
    for name in ("0001.jpg", "0009.jpg", "0049.jpg", "0094.jpg"):
        (photos / name).symlink_to(shared / "images" / name)
    outputs = []
    for k in range(2):
        out = tmp_path / f"out{k}"
        code = cli.main(["run", str(photos), "-o", str(out), "--threads", "1", "-q"])
        assert code in (0, confidence.NO_SUPPORT)
        outputs.append({p.relative_to(out).as_posix(): p.read_bytes() for p in sorted(out.rglob("*"))
                        if p.is_file() and (p.suffix in (".bin", ".ply") or p.name == "transforms.json")})
    report = json.loads((tmp_path / "out0" / "report.json").read_text())
    assert report["options"]["threads"] == 1
    assert {"transforms.json", "sparse/0/images.bin", "sparse/0/cameras.bin"} <= set(outputs[0])
    assert outputs[0] == outputs[1]
