"""The recipes in pipelines/ run end to end (small inputs; tiny random model where a prediction is needed)."""

import importlib.util
import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from PIL import Image
from test_hostile import default_signals

from rayinit.data.synthetic import synthesize
from rayinit.io import read_transforms

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
FOX5 = ["0014.jpg", "0018.jpg", "0019.jpg", "0021.jpg", "0022.jpg"]


def load(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / "pipelines" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module



def fox_folder(tmp_path: Path, names: list[str], extra_noise: bool = False) -> Path:
    if not (SHARED / "fox").is_dir():
        pytest.skip(f"shared data not found at {SHARED}")
    d = tmp_path / "images"
    d.mkdir(parents=True)
    for name in names:
        (d / name).symlink_to(SHARED / "fox" / "images" / name)
    if extra_noise:
        noise = np.random.default_rng(0).integers(0, 255, (960, 540, 3), dtype=np.uint8)
        Image.fromarray(noise).save(d / "zz_noise.jpg", quality=90)
    return d


def test_scripts_have_help():
    for name in ("nerfstudio_from_photos", "colmap_with_ray_fallback", "evaluate_scene"):
        out = subprocess.run([sys.executable, str(ROOT / "pipelines" / f"{name}.py"), "--help"],
                             capture_output=True, text=True)
        assert out.returncode == 0 and "usage" in out.stdout


def test_evaluate_scene_on_fox(capsys):
    if not (SHARED / "fox").is_dir():
        pytest.skip(f"shared data not found at {SHARED}")
    result = load("evaluate_scene").main(SHARED / "fox" / "transforms.json", views=6, stride=2, start=8,
                                         mode="auto", conf="fast")
    assert result["metrics"]["rot@15"] == 1.0 and result["metrics"]["n_valid"] == 6
    printed = capsys.readouterr().out
    assert "rot@15 1.00" in printed and printed.count("sfm") == 6


def test_colmap_workspace_completed_with_ray_fallback(tmp_path, tiny_model):
    """A COLMAP workspace where one image is not registered: the model keeps COLMAP's poses, the missing
    image gets a (tiny-model) prediction placed by the similarity and, unsupported by any match, is left
    out of the outputs (``--unsupported drop``) but reported; the database is untouched."""
    ws = tmp_path / "ws"
    images_dir = fox_folder(ws, FOX5, extra_noise=True)
    db = ws / "database.db"
    pycolmap.extract_features(db, images_dir, device=pycolmap.Device.cpu)
    pycolmap.match_exhaustive(db, device=pycolmap.Device.cpu)
    (ws / "sparse").mkdir()
    recs = pycolmap.incremental_mapping(db, images_dir, ws / "sparse")
    assert max(r.num_reg_images() for r in recs.values()) == 5
    before = db.read_bytes()
    report = load("colmap_with_ray_fallback").main(ws, tmp_path / "out", model=str(tiny_model))
    assert [r["source"] for r in report["images"]] == ["sfm"] * 5 + ["rays"]
    assert db.read_bytes() == before
    rec = pycolmap.Reconstruction(str(tmp_path / "out" / "sparse" / "0"))
    assert rec.num_reg_images() == 5 and rec.num_points3D() > 500
    original = max(recs.values(), key=lambda r: r.num_reg_images())
    by_name = {im.name: im for im in rec.images.values()}
    for im in original.images.values():  # COLMAP's poses kept as they were
        kept = by_name[im.name].cam_from_world().matrix()
        assert np.allclose(kept, im.cam_from_world().matrix(), atol=1e-9)
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert [r["source"] for r in report["images"]] == ["sfm"] * 5 + ["rays"]
    assert [r["written"] for r in report["images"]] == [True] * 5 + [False]
    assert report["outcome"] == {"posed": 6, "supported": 5, "written": 5, "no_pose_supported": False,
                                 "exit_code": 0}
    # the stages that ran report their seconds, as in rayinit run's report
    assert {"predict", "refine", "total", "export"} <= set(report["timings"])


def test_nerfstudio_from_photos(tmp_path, tiny_model):
    images_dir = fox_folder(tmp_path, FOX5, extra_noise=True)
    report = load("nerfstudio_from_photos").main(images_dir, tmp_path / "out", model=str(tiny_model))
    sources = [r["source"] for r in report["images"]]
    assert sources[:5] == ["sfm"] * 5 and sources[5] in ("rays", "rays+ba")
    scene = read_transforms(tmp_path / "out" / "transforms.json")
    assert scene.names == FOX5 and all(p.is_file() for p in scene.images)  # the noise image: dropped
    assert scene.points is not None and len(scene.points) > 500
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert [r["written"] for r in report["images"]] == [True] * 5 + [False]


def _cameras(out: Path) -> tuple[list[bool], np.ndarray, np.ndarray]:
    """Per image of a run's report (file order): written, and the camera-to-world OpenGL matrices and K
    of the written ones (transforms.json)."""
    report = json.loads((out / "report.json").read_text())
    meta = json.loads((out / "transforms.json").read_text())
    c2w = np.array([f["transform_matrix"] for f in meta["frames"]])
    K = np.array([[f.get(k, meta.get(k)) for k in ("fl_x", "fl_y", "cx", "cy")] for f in meta["frames"]])
    return [r["written"] for r in report["images"]], c2w, K


def test_pipelines_give_the_cameras_of_rayinit_run(tmp_path, tiny_model, monkeypatch):
    """pipelines/ call the stages ``rayinit run`` calls: on 4 fox views where SfM (SIFT) poses 3 and the
    learned fallback (guidance, two-view start, refinement, the choice of start) places the 4th, both
    recipes give the cameras of ``rayinit run`` with the same seed to 1e-6, and the same written and
    left-out images. The COLMAP recipe gets the workspace that ``rayinit run``'s own stages 1-2 write
    (their database, checked model and processing copies). One thread each, for bit-equal SfM."""
    from rayinit import run
    from rayinit.stages import images, refine, sfm

    for conf in (sfm.confs["default"], sfm.confs["matches_only"], refine.confs["default"]):
        monkeypatch.setitem(conf, "num_threads", 1)
    photos = fox_folder(tmp_path, ["0001.jpg", "0009.jpg", "0049.jpg", "0094.jpg"])
    run.main(photos, tmp_path / "run", model=str(tiny_model), seed=1, features="sift")
    written, c2w, K = _cameras(tmp_path / "run")
    assert written.count(True) >= 3 and len(c2w) == written.count(True)
    load("nerfstudio_from_photos").main(photos, tmp_path / "ns", model=str(tiny_model), features_name="sift",
                                        seed=1)
    work = tmp_path / "stages"
    image_set = images.main(images.confs["default"], photos, work / "images")
    sfm_conf = {**sfm.confs["default"], "features": "sift", "seed": 1}
    result = sfm.main(sfm_conf, image_set, work / "sfm")
    image_set = result.image_set
    assert result.n_registered == 3
    ws = tmp_path / "ws"
    (ws / "images").mkdir(parents=True)
    for image in image_set:
        (ws / "images" / image.work_name).write_bytes(image.work.read_bytes())
    (ws / "database.db").write_bytes(result.database.read_bytes())
    (ws / "sparse" / "0").mkdir(parents=True)
    result.reconstruction.write(ws / "sparse" / "0")
    load("colmap_with_ray_fallback").main(ws, tmp_path / "colmap", model=str(tiny_model), seed=1)
    for name in ("ns", "colmap"):
        other = _cameras(tmp_path / name)
        assert other[0] == written, name
        np.testing.assert_allclose(other[1], c2w, atol=1e-6, err_msg=name)
        np.testing.assert_allclose(other[2], K, atol=1e-6, err_msg=name)


@pytest.mark.parametrize("sig, code, word", [(signal.SIGINT, 130, "interrupted"),
                                             (signal.SIGTERM, 143, "terminated")])
def test_a_signal_stops_a_pipeline_as_it_stops_rayinit_run(tmp_path, tiny_model, sig, code, word):
    """nerfstudio_from_photos.py interrupted in its SfM stage: one line, the CLI's exit code, the work
    folder and the partial output removed, the previous output left as it was (rayinit.cli.guarded,
    rayinit.workspace.session)."""
    photos = tmp_path / "in"
    photos.mkdir()
    for i, im in enumerate(synthesize(3, 4, 160).images):
        Image.fromarray(im).save(photos / f"v{i}.png")
    out, tmp = tmp_path / "out", tmp_path / "tmp"
    out.mkdir()
    (out / "old.txt").write_text("previous run")
    tmp.mkdir()
    argv = [sys.executable, str(ROOT / "pipelines" / "nerfstudio_from_photos.py"), str(photos), str(out),
            "--model", str(tiny_model), "--features", "sift", "--overwrite"]
    env = {**os.environ, "TMPDIR": str(tmp), "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(argv, env=env, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True,
                            preexec_fn=default_signals)
    lines = []
    for line in proc.stderr:
        lines.append(line)
        if "[sfm]" in line:
            proc.send_signal(sig)
            break
    err = "".join(lines) + proc.communicate(timeout=300)[1]
    assert proc.returncode == code, err
    assert "Traceback" not in err and err.strip().splitlines()[-1] == f"nerfstudio_from_photos.py: {word}"
    assert [p.name for p in out.iterdir()] == ["old.txt"]
    assert list(tmp.iterdir()) == []
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in", "out", "tmp"]


def test_every_recipe_exits_as_rayinit_run_where_no_pose_is_supported(tmp_path, tiny_model):
    """Photos that share nothing (noise): ``rayinit run``, nerfstudio_from_photos.py and
    colmap_with_ray_fallback.py (on a COLMAP workspace of the same photos) all write their outputs and exit
    3 with the same one line, print no training command, say it in report.json (outcome, warnings), and
    leave nothing in $TMPDIR (no glog files)."""
    from test_hostile import photo_folder

    from rayinit.stages.export import confidence

    photos = photo_folder(tmp_path / "photos", size=(160, 120))
    ws = tmp_path / "ws"
    shutil.copytree(photos, ws / "images")
    pycolmap.extract_features(ws / "database.db", ws / "images", device=pycolmap.Device.cpu)
    pycolmap.match_exhaustive(ws / "database.db", device=pycolmap.Device.cpu)
    model = ["--model", str(tiny_model)]
    scripts = ROOT / "pipelines"
    commands = {
        "rayinit run": [sys.executable, "-m", "rayinit.cli", "run", str(photos), "-o", str(tmp_path / "run"),
                        "--features", "sift", *model],
        "nerfstudio_from_photos.py": [sys.executable, str(scripts / "nerfstudio_from_photos.py"), str(photos),
                                      str(tmp_path / "ns"), "--features", "sift", *model],
        "colmap_with_ray_fallback.py": [sys.executable, str(scripts / "colmap_with_ray_fallback.py"), str(ws),
                                        str(tmp_path / "colmap"), *model],
    }
    for (prog, argv), out in zip(commands.items(), ("run", "ns", "colmap"), strict=True):
        tmp = tmp_path / f"tmp_{out}"
        tmp.mkdir()
        done = subprocess.run(argv, env={**os.environ, "TMPDIR": str(tmp), "OMP_NUM_THREADS": "1"},
                              capture_output=True, text=True, timeout=600)
        assert done.returncode == confidence.NO_SUPPORT, (prog, done.stderr[-3000:])
        assert done.stderr.strip().splitlines()[-1] == (
            f"{prog}: no pose is supported by the images (exit code 3): {tmp_path / out} holds learned "
            "guesses to look at, not to train on"), prog
        assert "ns-train" not in done.stdout, prog
        report = json.loads((tmp_path / out / "report.json").read_text())
        assert report["outcome"] == {"posed": 3, "supported": 0, "written": 3, "no_pose_supported": True,
                                     "exit_code": 3}, prog
        assert confidence.NO_SUPPORT_WARNING in report["warnings"], prog
        assert list(tmp.iterdir()) == [], (prog, list(tmp.iterdir()))
