"""Tests of rayinit.io (transforms.json, COLMAP, LLFF, cameras.json, PLY, atomic) and `rayinit convert`."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from PIL import Image
from scipy.spatial.transform import Rotation

from rayinit import cli
from rayinit.conventions import intrinsics_matrix, to_opengl_c2w
from rayinit.io import (
    atomic_output,
    atomic_write_text,
    read_cameras_json,
    read_colmap,
    read_llff,
    read_ply,
    read_scene,
    read_transforms,
    write_cameras_json,
    write_colmap,
    write_llff,
    write_ply,
    write_scene,
    write_transforms,
)
from rayinit.io.colmap import camera_intrinsics, cameras_to_reconstruction, colmap_camera, posed_cameras
from rayinit.scene import Cameras, Scene

TOL = 1e-9


def make_scene(root: Path, n: int = 5, model: str = "PINHOLE", shared: bool = True, points: bool = False,
               masks: bool = False, seed: int = 0, files: bool = False) -> Scene:
    """A random scene (world-to-camera OpenCV) with images root/images/NNN.png (written if ``files``)."""
    rng = np.random.default_rng(seed)
    R = Rotation.random(n, random_state=seed).as_matrix()
    t = rng.normal(size=(n, 3))
    W, H = (64, 48) if shared else (None, None)
    sizes = np.array([[W or int(rng.integers(40, 80)), H or int(rng.integers(30, 60))] for _ in range(n)])
    f = rng.uniform(50, 90, 1 if shared else n) * np.ones(n)
    fy = f if model == "SIMPLE_PINHOLE" else f * rng.uniform(0.95, 1.05, 1 if shared else n)
    cx = sizes[:, 0] / 2 + rng.uniform(-3, 3, 1 if shared else n)
    cy = sizes[:, 1] / 2 + rng.uniform(-3, 3, 1 if shared else n)
    K = intrinsics_matrix(f, fy, cx, cy)
    dist = np.zeros((n, 4))
    if model == "OPENCV":
        dist[:] = rng.normal(size=(1 if shared else n, 4)) * [0.05, 0.01, 0.001, 0.001]
    images = [root / "images" / f"{i:03d}.png" for i in range(n)]
    mask_paths = [root / "masks" / f"{i:03d}.png" for i in range(n)] if masks else None
    if files:
        (root / "images").mkdir(parents=True, exist_ok=True)
        for p, (w, h) in zip(images, sizes, strict=True):
            Image.new("RGB", (int(w), int(h)), (128, 64, 32)).save(p)
    pts = rng.normal(size=(30, 3)) if points else None
    cols = rng.integers(0, 256, (30, 3)).astype(np.uint8) if points else None
    return Scene(Cameras(R, t, K, sizes, dist, [model] * n), images, mask_paths, pts, cols)


def assert_same_cameras(a: Scene, b: Scene, tol: float = TOL, models: bool = False) -> None:
    ca, cb = a.cameras, b.cameras
    assert len(ca) == len(cb)
    for name in ("R", "t", "K", "dist"):
        assert np.abs(getattr(ca, name) - getattr(cb, name)).max() < tol, name
    assert np.array_equal(ca.sizes, cb.sizes)
    assert [Path(p).resolve() for p in a.images] == [Path(p).resolve() for p in b.images]
    if models:
        assert ca.models == cb.models


# ------------------------------------------------------------------ transforms.json


@pytest.mark.parametrize("model", ["PINHOLE", "SIMPLE_PINHOLE", "OPENCV"])
@pytest.mark.parametrize("shared", [True, False])
def test_transforms_round_trip(tmp_path, model, shared):
    scene = make_scene(tmp_path, model=model, shared=shared, masks=True)
    path = write_transforms(scene, tmp_path / "transforms.json")
    meta = json.loads(path.read_text())
    assert meta["camera_model"] == ("OPENCV" if model == "OPENCV" else "PINHOLE")
    assert ("fl_x" in meta) == shared and ("fl_x" in meta["frames"][0]) == (not shared)
    assert ("k1" in meta or "k1" in meta["frames"][0]) == (model == "OPENCV")
    assert meta["frames"][0]["file_path"] == "images/000.png"
    assert meta["frames"][0]["mask_path"] == "masks/000.png"
    c2w = np.asarray(meta["frames"][1]["transform_matrix"])
    assert np.allclose(c2w, to_opengl_c2w(scene.cameras.R[1], scene.cameras.t[1])[0])
    back = read_transforms(path)
    assert_same_cameras(scene, back)
    assert [Path(m) for m in back.masks] == scene.masks
    assert back.points is None


def test_transforms_points_and_ply(tmp_path):
    scene = make_scene(tmp_path, points=True)
    path = write_transforms(scene, tmp_path / "out" / "transforms.json", extra={"aabb_scale": 16})
    meta = json.loads(path.read_text())
    assert meta["ply_file_path"] == "sparse_pc.ply" and meta["aabb_scale"] == 16
    assert meta["frames"][0]["file_path"] == "../images/000.png"
    back = read_transforms(path)
    assert np.array_equal(back.points, scene.points) and np.array_equal(back.colors, scene.colors)
    assert back.extra["transforms"] == {"aabb_scale": 16}
    assert_same_cameras(scene, back)
    # custom PLY location
    path2 = write_transforms(scene, tmp_path / "t2.json", ply_path=tmp_path / "pc" / "points.ply")
    assert json.loads(path2.read_text())["ply_file_path"] == "pc/points.ply"


def test_ply_round_trip(tmp_path):
    pts = np.random.default_rng(1).normal(size=(100, 3))
    cols = np.random.default_rng(2).integers(0, 256, (100, 3)).astype(np.uint8)
    write_ply(tmp_path / "a.ply", pts, cols)
    p2, c2 = read_ply(tmp_path / "a.ply")
    assert np.array_equal(p2, pts) and np.array_equal(c2, cols)
    write_ply(tmp_path / "b.ply", pts)
    assert read_ply(tmp_path / "b.ply")[1] is None
    with pytest.raises(FileNotFoundError):
        read_ply(tmp_path / "missing.ply")


def test_instant_ngp_flavour(tmp_path):
    """NeRF-synthetic / instant-ngp: camera_angle_x, sizes from the image, paths without extension."""
    (tmp_path / "train").mkdir()
    Image.new("RGBA", (80, 60)).save(tmp_path / "train" / "r_0.png")
    Image.new("RGBA", (80, 60)).save(tmp_path / "train" / "r_1.png")
    c2w = np.eye(4)
    c2w[2, 3] = 4.0
    meta = {"camera_angle_x": 0.6911112070083618, "aabb_scale": 4, "scale": 0.33,
            "frames": [{"file_path": "./train/r_0", "transform_matrix": c2w.tolist(), "rotation": 0.01},
                       {"file_path": "./train/r_1", "transform_matrix": c2w.tolist()}]}
    path = tmp_path / "transforms_train.json"
    path.write_text(json.dumps(meta))
    scene = read_scene(path)
    f = 0.5 * 80 / np.tan(0.5 * 0.6911112070083618)
    assert np.allclose(scene.cameras.K[0], intrinsics_matrix(f, f, 40, 30)[0])
    assert scene.cameras.sizes.tolist() == [[80, 60], [80, 60]]
    assert scene.images[0] == tmp_path / "train" / "r_0.png"
    assert scene.extra["transforms"] == {"aabb_scale": 4, "scale": 0.33}
    assert np.allclose(scene.cameras.t[0], [0, 0, 4])  # OpenGL camera at z=4 looking down -z
    # camera_angle_y gives fl_y when there is no fl_x
    meta["camera_angle_y"] = 0.5
    path.write_text(json.dumps(meta))
    fy = 0.5 * 60 / np.tan(0.25)
    assert np.isclose(read_transforms(path).cameras.K[0, 1, 1], fy)


def test_fox_style_intrinsics_take_precedence(tmp_path):
    meta = {"camera_angle_x": 1.0, "fl_x": 100.0, "fl_y": 101.0, "cx": 30.0, "cy": 20.0, "w": 64, "h": 48,
            "k1": 0.1, "k2": -0.05, "p1": 0.001, "p2": -0.002,
            "frames": [{"file_path": "images/a.jpg", "transform_matrix": np.eye(4).tolist()}]}
    path = tmp_path / "transforms.json"
    path.write_text(json.dumps(meta))
    scene = read_transforms(path)
    assert np.allclose(scene.cameras.K[0], intrinsics_matrix(100, 101, 30, 20)[0])
    assert np.allclose(scene.cameras.dist[0], [0.1, -0.05, 0.001, -0.002])
    assert scene.cameras.models == ["OPENCV"]


EYE = np.eye(4).tolist()


def _write_meta(path: Path, meta) -> Path:
    path.write_text(meta if isinstance(meta, str) else json.dumps(meta))
    return path


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda m: "{not json", "invalid JSON"),
        (lambda m: {**m, "frames": []}, "frames"),
        (lambda m: {**m, "camera_model": "OPENCV_FISHEYE"}, "OPENCV_FISHEYE"),
        (lambda m: {k: v for k, v in m.items() if k not in ("fl_x", "fl_y")}, "focal length"),
        (lambda m: {**m, "frames": [{"file_path": "a.png"}]}, "frame 0 (a.png): missing 'transform_matrix'"),
        (lambda m: {**m, "frames": [{"transform_matrix": EYE}]}, "frame 0: missing 'file_path'"),
        (lambda m: {**m, "frames": [{"file_path": "a.png", "transform_matrix": EYE[:3]}]}, "4x4"),
        (lambda m: {**m, "frames": [{"file_path": "a.png", "transform_matrix": EYE[:3] + [[0, 0, 0, "x"]]}]},
         "numeric"),
        (lambda m: {**m, "frames": [{"file_path": "a.png", "transform_matrix": (2 * np.eye(4)).tolist()}]},
         "last row"),
        (lambda m: {**m, "fl_x": "NaN"}, "fl_x"),
        (lambda m: {**m, "k3": 0.1}, "k3"),
        (lambda m: {**m, "w": 2**63}, "image size must be integers 1 to 2147483647"),
    ],
)
def test_transforms_broken_files(tmp_path, mutate, message):
    good = {"fl_x": 50.0, "fl_y": 50.0, "cx": 32.0, "cy": 24.0, "w": 64, "h": 48,
            "frames": [{"file_path": "a.png", "transform_matrix": np.eye(4).tolist()}]}
    path = _write_meta(tmp_path / "transforms.json", mutate(good))
    with pytest.raises(ValueError, match="transforms.json") as err:
        read_transforms(path)
    assert message in str(err.value)


def test_transforms_nan_and_non_rotation(tmp_path):
    M = np.eye(4)
    M[0, 1] = np.nan
    meta = {"fl_x": 50.0, "w": 64, "h": 48,
            "frames": [{"file_path": "a.png", "transform_matrix": M.tolist()}]}
    path = tmp_path / "transforms.json"
    path.write_text(json.dumps(meta))  # Python writes NaN
    with pytest.raises(ValueError, match="frame 0 .*NaN"):
        read_transforms(path)
    meta["frames"][0]["transform_matrix"] = np.diag([2.0, 1.0, 1.0, 1.0]).tolist()
    path.write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="not a rotation"):
        read_transforms(path)
    meta["frames"][0]["transform_matrix"] = np.eye(4).tolist()
    meta.pop("w")
    path.write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="image .* not found"):
        read_transforms(path)


# ------------------------------------------------------------------ COLMAP


def _pycolmap_matches(scene: Scene, model_dir: Path, image_root: Path) -> None:
    """pycolmap reads the model and its poses and camera params equal the scene's."""
    rec = pycolmap.Reconstruction(str(model_dir))
    by_name = {im.name: im for im in rec.images.values()}
    for i, image in enumerate(scene.images):
        im = by_name[image.relative_to(image_root).as_posix()]
        pose = im.cam_from_world().matrix()
        assert np.abs(pose[:, :3] - scene.cameras.R[i]).max() < TOL
        assert np.abs(pose[:, 3] - scene.cameras.t[i]).max() < TOL
        cam = rec.cameras[im.camera_id]
        K, d = scene.cameras.K[i], scene.cameras.dist[i]
        pinhole = [K[0, 0], K[1, 1], K[0, 2], K[1, 2]]
        expected = {"SIMPLE_PINHOLE": [K[0, 0], K[0, 2], K[1, 2]], "PINHOLE": pinhole,
                    "OPENCV": [*pinhole, *d]}[scene.cameras.models[i]]
        assert cam.model.name == scene.cameras.models[i]
        assert np.abs(np.asarray(cam.params) - expected).max() < TOL
        assert (cam.width, cam.height) == tuple(scene.cameras.sizes[i])


@pytest.mark.parametrize("model", ["PINHOLE", "SIMPLE_PINHOLE", "OPENCV"])
@pytest.mark.parametrize("text", [False, True])
@pytest.mark.parametrize("points", [False, True])
def test_colmap_round_trip(tmp_path, model, text, points):
    scene = make_scene(tmp_path, model=model, shared=model != "PINHOLE", points=points, files=True)
    model_dir = write_colmap(scene, tmp_path / "sparse" / "0", text=text)
    names = {p.name for p in model_dir.iterdir()}
    ext = "txt" if text else "bin"
    assert {f"cameras.{ext}", f"images.{ext}", f"points3D.{ext}"} <= names
    _pycolmap_matches(scene, model_dir, tmp_path / "images")
    rec = pycolmap.Reconstruction(str(model_dir))
    assert rec.num_cameras() == (1 if model != "PINHOLE" else len(scene))
    back = read_colmap(tmp_path)  # workspace with sparse/0 and images/
    assert_same_cameras(scene, back, models=True)
    if points:
        assert np.abs(back.points - scene.points).max() < TOL and np.array_equal(back.colors, scene.colors)
    else:
        assert back.points is None


def test_colmap_models_upgraded_and_radial_read(tmp_path):
    scene = make_scene(tmp_path, model="PINHOLE")
    scene.cameras.models = ["SIMPLE_PINHOLE"] * len(scene)  # fx != fy: written as PINHOLE, no loss
    write_colmap(scene, tmp_path / "m")
    back = read_colmap(tmp_path / "m", image_root=tmp_path / "images")
    assert_same_cameras(scene, back)
    assert back.cameras.models[0] == "PINHOLE"
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(model="SIMPLE_RADIAL", width=64, height=48,
                                                    params=[60, 32, 24, 0.03], camera_id=1))
    rec.add_camera_with_trivial_rig(pycolmap.Camera(model="RADIAL", width=64, height=48,
                                                    params=[60, 32, 24, 0.03, -0.01], camera_id=2))
    for i in (1, 2):
        rec.add_image_with_trivial_frame(
            pycolmap.Image(name=f"b{i}.png", keypoints=np.zeros((0, 2)), camera_id=i, image_id=i),
            pycolmap.Rigid3d(pycolmap.Rotation3d(np.eye(3)), np.array([0.0, 0, i])))
    (tmp_path / "r").mkdir()
    rec.write(str(tmp_path / "r"))
    s = read_colmap(tmp_path / "r")
    assert s.cameras.models == ["OPENCV", "OPENCV"]
    assert np.allclose(s.cameras.dist, [[0.03, 0, 0, 0], [0.03, -0.01, 0, 0]])
    assert s.images[0] == tmp_path / "b1.png"  # default image root: the model's parent


def _one_image_text_model(folder: Path, camera: pycolmap.Camera) -> None:
    """A text COLMAP model in ``folder``: ``camera`` (id 1) and one posed image a.png at the origin."""
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(camera)
    rec.add_image_with_trivial_frame(pycolmap.Image(name="a.png", keypoints=np.zeros((0, 2)), camera_id=1,
                                                    image_id=1),
                                     pycolmap.Rigid3d(pycolmap.Rotation3d(np.eye(3)), np.zeros(3)))
    folder.mkdir()
    rec.write_text(str(folder))


def test_colmap_unsupported_model_and_broken(tmp_path):
    _one_image_text_model(tmp_path / "f", pycolmap.Camera(model="OPENCV_FISHEYE", width=64, height=48,
                                                          params=[60, 60, 32, 24, 0, 0, 0, 0], camera_id=1))
    with pytest.raises(ValueError, match="OPENCV_FISHEYE"):
        read_colmap(tmp_path / "f")
    (tmp_path / "f" / "cameras.txt").write_text("1 PINHOLE garbage\n")
    with pytest.raises(ValueError, match="pycolmap could not read"):
        read_colmap(tmp_path / "f")
    with pytest.raises(ValueError, match="no COLMAP model"):
        read_colmap(tmp_path)


@pytest.mark.parametrize("width", [0, 2**31, 2**63])
def test_colmap_camera_size_out_of_range_is_refused(tmp_path, width):
    """A model stating an image side of 0 or one no int64 array of rayinit holds is refused by name."""
    _one_image_text_model(tmp_path / "f", pycolmap.Camera(model="PINHOLE", width=64, height=48,
                                                          params=[60, 60, 32, 24], camera_id=1))
    cameras = tmp_path / "f" / "cameras.txt"
    cameras.write_text(cameras.read_text().replace("PINHOLE 64 48", f"PINHOLE {width} 48"))
    assert pycolmap.Reconstruction(str(tmp_path / "f")).cameras[1].width == width
    with pytest.raises(ValueError, match=f"camera 1 \\(image a.png\\) has size {width} x 48 pixels"):
        read_colmap(tmp_path / "f")



@pytest.mark.parametrize("size", [[0, 48], [64, -1], [2**31, 48], [2**63, 48], [2**64 + 5, 48], [np.nan, 48]])
def test_cameras_refuse_image_sizes_out_of_range(size):
    """Cameras refuse an image side below 1 or from 2**31 (no silent int64 wrap), naming the camera."""
    eye = np.eye(3)[None]
    with pytest.raises(ValueError, match="camera 1 has image size .* each side must be 1 to 2147483647"):
        Cameras(np.repeat(eye, 2, 0), np.zeros((2, 3)), np.repeat(eye, 2, 0), [[64, 48], size])
    assert Cameras(eye, np.zeros((1, 3)), eye, [[2**31 - 1, 1]]).sizes.tolist() == [[2**31 - 1, 1]]

CAMERA_PARAMS = {"SIMPLE_PINHOLE": [60.0, 32.0, 24.5], "PINHOLE": [60.0, 61.25, 32.0, 24.5],
                 "SIMPLE_RADIAL": [60.0, 32.0, 24.5, 0.03], "RADIAL": [60.0, 32.0, 24.5, 0.03, -0.01],
                 "OPENCV": [60.0, 61.25, 32.0, 24.5, 0.03, -0.01, 0.001, -0.002]}


@pytest.mark.parametrize("model", list(CAMERA_PARAMS))
def test_colmap_camera_conversion_is_exact_both_ways(model):
    """pycolmap camera -> K, dist -> camera: the same params bit for bit; a wanted model that cannot hold
    K and dist gives way to the smallest that can (here the camera's own), one that can is kept."""
    params = CAMERA_PARAMS[model]
    K, dist, ours = camera_intrinsics(pycolmap.Camera(model=model, width=64, height=48, params=params))
    assert ours == (model if model in ("SIMPLE_PINHOLE", "PINHOLE", "OPENCV") else "OPENCV")
    for wanted in ("SIMPLE_PINHOLE", model, "OPENCV"):
        camera = colmap_camera(K, dist, (64, 48), 3, model=wanted)
        assert camera.model.name == (model if wanted == "SIMPLE_PINHOLE" else wanted)
        assert (camera.width, camera.height, camera.camera_id) == (64, 48, 3)
        K2, dist2, _ = camera_intrinsics(camera)
        assert np.array_equal(K2, K) and np.array_equal(dist2, dist)
    assert list(colmap_camera(K, dist, (64, 48), 1, model=model).params) == params
    default = colmap_camera(K, dist, (64, 48), 1).model.name  # PINHOLE wanted
    assert default == ("PINHOLE" if model == "SIMPLE_PINHOLE" else model)
    with pytest.raises(ValueError, match="FOV"):
        colmap_camera(K, dist, (64, 48), 1, model="FOV")


def test_unreadable_camera_model_names_the_model_and_camera():
    camera = pycolmap.Camera(model="OPENCV_FISHEYE", width=64, height=48, params=[60, 60, 32, 24, 0, 0, 0, 0],
                             camera_id=4)
    with pytest.raises(ValueError, match="here: camera 4 has model OPENCV_FISHEYE; supported: SIMPLE_PIN"):
        camera_intrinsics(camera, "here")


@pytest.mark.parametrize("shared", [False, True])
def test_cameras_to_reconstruction_and_back(tmp_path, shared):
    """The one builder and the one reader of posed pycolmap cameras undo each other (names sorted)."""
    scene = make_scene(tmp_path, model="OPENCV", shared=shared)
    cams = scene.cameras
    names = [f"{c}.png" for c in "ecadb"]
    keypoints = [np.full((i, 2), i + 0.5) for i in range(len(names))]
    rec = cameras_to_reconstruction(names, cams, keypoints, shared=shared)
    assert rec.num_cameras() == (1 if shared else len(names))
    assert sorted(rec.images) == [1, 2, 3, 4, 5] and rec.images[3].name == "a.png"
    assert np.array_equal(np.array([p.xy for p in rec.images[3].points2D]), keypoints[2])
    rec.deregister_frame(rec.images[2].frame_id)  # c.png: no pose
    back_names, back = posed_cameras(rec)
    assert back_names == ["a.png", "b.png", "d.png", "e.png"]
    order = [names.index(n) for n in back_names]
    for name in ("R", "t", "K", "dist", "sizes"):
        assert np.abs(getattr(back, name) - getattr(cams, name)[order]).max() < TOL, name
    assert back.models == ["OPENCV"] * 4
    plain = make_scene(tmp_path, model="SIMPLE_PINHOLE", shared=shared).cameras
    for model, written in ((None, "SIMPLE_PINHOLE"), ("PINHOLE", "PINHOLE")):
        rec = cameras_to_reconstruction(names, plain, model=model, shared=shared)
        assert {c.model.name for c in rec.cameras.values()} == {written}


def test_colmap_image_outside_root(tmp_path):
    scene = make_scene(tmp_path)
    with pytest.raises(ValueError, match="image root"):
        write_colmap(scene, tmp_path / "m", image_root=tmp_path / "elsewhere")


def test_transforms_colmap_transforms_lossless(tmp_path):
    scene = make_scene(tmp_path, model="OPENCV", shared=False, points=True)
    write_transforms(scene, tmp_path / "a.json")
    s1 = read_transforms(tmp_path / "a.json")
    write_colmap(s1, tmp_path / "model", text=True)
    s2 = read_colmap(tmp_path / "model", image_root=tmp_path / "images")
    write_transforms(s2, tmp_path / "b.json")
    s3 = read_transforms(tmp_path / "b.json")
    for s in (s1, s2, s3):
        assert_same_cameras(scene, s)
    assert np.abs(s3.points - scene.points).max() < TOL and np.array_equal(s3.colors, scene.colors)


# ------------------------------------------------------------------ LLFF, cameras.json, detection


def test_llff_round_trip(tmp_path):
    scene = make_scene(tmp_path, model="SIMPLE_PINHOLE", files=True)
    K = scene.cameras.K
    K[:, 0, 2], K[:, 1, 2] = 32.0, 24.0
    bounds = np.tile([0.5, 7.0], (len(scene), 1))
    write_llff(scene, tmp_path, bounds)
    (tmp_path / "masks").mkdir()
    Image.new("L", (64, 48)).save(tmp_path / "masks" / "001.png")
    back = read_llff(tmp_path)
    assert_same_cameras(scene, back)
    assert np.allclose(back.extra["bounds"], bounds)
    assert back.masks[1] == tmp_path / "masks" / "001.png" and back.masks[0] is None
    with pytest.raises(FileExistsError):
        write_llff(scene, tmp_path, bounds)
    # a downscaled image folder scales the focal length
    (tmp_path / "images_2").mkdir()
    for p in scene.images:
        Image.new("RGB", (32, 24)).save(tmp_path / "images_2" / p.name)
    half = read_llff(tmp_path, images_subdir="images_2")
    assert np.allclose(half.cameras.K[:, 0, 0], K[:, 0, 0] / 2) and np.allclose(half.cameras.K[:, 0, 2], 16)
    (tmp_path / "images" / "extra.png").write_bytes((tmp_path / "images" / "000.png").read_bytes())
    with pytest.raises(ValueError, match="poses but"):
        read_llff(tmp_path)


def test_cameras_json_round_trip_and_pixel_shift(tmp_path):
    scene = make_scene(tmp_path, model="PINHOLE", masks=True)
    path = write_cameras_json(scene, tmp_path / "cameras.json")
    meta = json.loads(path.read_text())
    assert meta["convention"] == "opencv_w2c" and meta["frames"][0]["file"] == "images/000.png"
    assert np.isclose(meta["frames"][0]["K"][0][2], scene.cameras.K[0, 0, 2] - 0.5)  # (0, 0) pixel centre
    back = read_scene(tmp_path / "cameras.json")
    assert_same_cameras(scene, back)
    assert back.masks == scene.masks
    meta["frames"][0]["R"] = [[1, 0], [0, 1]]
    path.write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=r"frame 0 \(images/000.png\): 'R' must have shape"):
        read_cameras_json(path)


def test_read_scene_detection(tmp_path):
    scene = make_scene(tmp_path, files=True)
    write_transforms(scene, tmp_path / "ns" / "transforms.json")
    assert len(read_scene(tmp_path / "ns")) == len(scene)
    write_scene(scene, tmp_path / "colmap_out")
    back = read_scene(tmp_path / "colmap_out" / "cameras.bin", image_root=tmp_path / "images")
    assert_same_cameras(scene, back)
    with pytest.raises(ValueError, match="looked for transforms.json, cameras.json, poses_bounds.npy"):
        read_scene(tmp_path / "images")
    with pytest.raises(FileNotFoundError):
        read_scene(tmp_path / "nothing")


# ------------------------------------------------------------------ atomic outputs


def test_atomic_output_file_and_folder(tmp_path):
    target = tmp_path / "out.txt"
    atomic_write_text(target, "old")
    with pytest.raises(FileExistsError, match=r"out.txt.*--overwrite"):
        with atomic_output(target):
            pass
    with pytest.raises(RuntimeError, match="boom"):
        with atomic_output(target, overwrite=True) as tmp:
            tmp.write_text("new")
            raise RuntimeError("boom")
    assert target.read_text() == "old"
    with atomic_output(target, overwrite=True) as tmp:
        tmp.write_text("new")
    assert target.read_text() == "new"
    folder = tmp_path / "model"
    with atomic_output(folder) as tmp:
        tmp.mkdir()
        (tmp / "a").write_text("1")
    with pytest.raises(KeyError):
        with atomic_output(folder, overwrite=True) as tmp:
            tmp.mkdir()
            (tmp / "b").write_text("2")
            raise KeyError("fail")
    assert [p.name for p in folder.iterdir()] == ["a"]
    with atomic_output(folder, overwrite=True) as tmp:
        tmp.mkdir()
        (tmp / "b").write_text("2")
    assert [p.name for p in folder.iterdir()] == ["b"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model", "out.txt"]  # no temporaries left


def test_writers_refuse_overwrite(tmp_path):
    scene = make_scene(tmp_path)
    write_transforms(scene, tmp_path / "t.json")
    write_colmap(scene, tmp_path / "m")
    with pytest.raises(FileExistsError):
        write_transforms(scene, tmp_path / "t.json")
    with pytest.raises(FileExistsError):
        write_colmap(scene, tmp_path / "m")
    write_colmap(scene, tmp_path / "m", overwrite=True, text=True)
    assert (tmp_path / "m" / "cameras.txt").exists() and not (tmp_path / "m" / "cameras.bin").exists()
    (tmp_path / "empty").mkdir()
    write_colmap(scene, tmp_path / "empty")  # an empty folder counts as absent


# ------------------------------------------------------------------ rayinit convert


def test_convert_cli_both_ways(tmp_path, capsys):
    scene = make_scene(tmp_path, model="OPENCV", shared=False, points=True, masks=True)
    write_transforms(scene, tmp_path / "in.json")
    assert cli.main(["convert", str(tmp_path / "in.json"), str(tmp_path / "model")]) == 0
    out = capsys.readouterr().out
    assert "converted 5 cameras" in out and "COLMAP binary model" in out
    assert cli.main(["convert", str(tmp_path / "model"), str(tmp_path / "out.json"),
                     "--image-root", str(tmp_path / "images")]) == 0
    back = read_transforms(tmp_path / "out.json")
    assert_same_cameras(scene, back)
    assert np.abs(back.points - scene.points).max() < TOL
    assert cli.main(["convert", str(tmp_path / "out.json"), str(tmp_path / "model_txt"), "--text"]) == 0
    assert (tmp_path / "model_txt" / "images.txt").exists()
    # refuses to overwrite, then does with --overwrite
    assert cli.main(["convert", str(tmp_path / "in.json"), str(tmp_path / "model")]) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert cli.main(["convert", str(tmp_path / "in.json"), str(tmp_path / "model"), "--overwrite"]) == 0


def test_convert_cli_bad_input(tmp_path, capsys):
    assert cli.main(["convert", str(tmp_path / "missing.json"), str(tmp_path / "o.json")]) == 2
    (tmp_path / "bad.json").write_text("{")
    assert cli.main(["convert", str(tmp_path / "bad.json"), str(tmp_path / "o.json")]) == 2
    assert "invalid JSON" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert cli.main(["convert", str(tmp_path / "empty"), str(tmp_path / "o.json")]) == 2
    assert not (tmp_path / "o.json").exists()


def test_convert_help(capsys):
    with pytest.raises(SystemExit):
        cli.main(["convert", "--help"])
    out = capsys.readouterr().out
    for word in ("transforms.json", "COLMAP", "poses_bounds.npy", "OpenGL", "OpenCV", "--overwrite", "--text",
                 "--image-root", "(0.5, 0.5)"):
        assert word in out


def test_paths_relative_or_absolute(tmp_path):
    scene = make_scene(tmp_path, n=2)
    scene.images[1] = Path("/nonexistent-rayinit-root/b.png")  # shares only "/" with tmp_path
    meta = json.loads(write_transforms(scene, tmp_path / "sub" / "t.json").read_text())
    assert [f["file_path"] for f in meta["frames"]] == ["../images/000.png", scene.images[1].as_posix()]
    back = read_transforms(tmp_path / "sub" / "t.json")
    assert back.images == [tmp_path / "images" / "000.png", scene.images[1]]
