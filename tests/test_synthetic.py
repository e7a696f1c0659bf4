"""Procedural multi-view renders: determinism, masks and boxes, and cameras that agree with the pixels."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import pytest
from scipy.spatial.transform import Rotation

from rayinit import cli, synth
from rayinit.data.synthetic import RIGS, build_scene, mask_boxes, synthesize
from rayinit.epipolar import epipolar_errors, sift_matches
from rayinit.io.nerfstudio import read_transforms
from rayinit.scene import Cameras, Scene

ROOT = Path(__file__).resolve().parents[1]


def project(cams: Cameras, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera OpenCV cameras, world points (M, 3) -> pixels (N, M, 2) and depths (N, M)."""
    x = np.einsum("nij,mj->nmi", cams.R, points) + cams.t[:, None]
    uvw = np.einsum("nij,nmj->nmi", cams.K, x)
    return uvw[..., :2] / uvw[..., 2:], x[..., 2]


def images_digest(seed: int) -> str:
    views = synthesize(seed, 3, size=96)
    return hashlib.sha256(views.images.tobytes() + views.masks.tobytes()).hexdigest()


def rich_seed(start: int = 0) -> int:
    """The first seed >= start whose object is covered by 'dead leaves' textures (rich for SIFT)."""
    for seed in range(start, start + 300):
        scene = build_scene(seed)
        if all(m.name == "leaves" for m in scene.materials) and not scene.mesh.symmetric:
            return seed
    raise AssertionError("no richly textured seed found")


def test_same_seed_same_bytes_and_different_seeds_differ():
    a, b = synthesize(3, 4, size=96), synthesize(3, 4, size=96)
    assert a.images.dtype == np.uint8 and a.images.shape == (4, 96, 96, 3)
    assert a.images.tobytes() == b.images.tobytes() and np.array_equal(a.masks, b.masks)
    assert np.array_equal(a.cameras.R, b.cameras.R) and np.array_equal(a.cameras.K, b.cameras.K)
    assert a.meta == b.meta
    c = synthesize(4, 4, size=96)
    assert not np.array_equal(a.images, c.images) and a.meta != c.meta
    # a fresh interpreter gives the same bytes (no dependence on hashing or import order)
    code = "from tests.test_synthetic import images_digest; print(images_digest(3))"
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == images_digest(3)


def test_object_depends_on_the_seed_only():
    a, b = synthesize(11, 2, size=64), synthesize(11, 5, size=128, rig="sphere")
    assert a.meta["object"] == b.meta["object"] and a.meta["parts"] == b.meta["parts"]
    assert np.array_equal(a.points, b.points)


def test_mask_boxes_are_tight_pixel_edges():
    mask = np.zeros((1, 10, 12), bool)
    mask[0, 2:5, 3:8] = True  # rows 2..4, columns 3..7
    assert mask_boxes(mask).tolist() == [[3.0, 2.0, 8.0, 5.0]]
    assert np.isnan(mask_boxes(np.zeros((1, 4, 4), bool))).all()


@pytest.mark.parametrize("rig", RIGS)
def test_masks_boxes_cameras_consistent(rig):
    for seed in range(4):
        v = synthesize(seed, 6, size=128, rig=rig)
        assert v.meta["rig"] == rig and isinstance(v.meta["symmetric"], bool) and v.meta["object"]
        assert v.masks.shape == (6, 128, 128) and v.masks.dtype == bool
        area = v.masks.mean(axis=(1, 2))
        assert (area > 0.03).all() and (area < 0.9).all()
        assert np.array_equal(v.boxes, mask_boxes(v.masks))
        x0, y0, x1, y1 = v.boxes.T
        assert ((0 <= x0) & (x0 < x1) & (x1 <= 128) & (0 <= y0) & (y0 < y1) & (y1 <= 128)).all()
        assert ((v.depths > 0) == v.masks).all()
        cams = v.cameras
        assert np.allclose(cams.R @ cams.R.transpose(0, 2, 1), np.eye(3), atol=1e-9)
        assert np.allclose(np.linalg.det(cams.R), 1.0)
        fov = np.degrees(2 * np.arctan(64 / cams.K[:, 0, 0]))
        assert ((fov > 29.9) & (fov < 70.1)).all()
        assert (np.abs(cams.K[:, :2, 2] - 64) <= 0.03 * 128 + 1e-9).all()
        # the object centre (world origin) projects inside every view, in front of the camera
        uv, z = project(cams, np.zeros((1, 3)))
        assert (z > 0).all() and ((uv > 0) & (uv < 128)).all()


def test_surface_points_land_on_the_mask_and_depths_lie_on_the_mesh():
    seed = 5
    v, scene = synthesize(seed, 6, size=160), build_scene(seed)
    uv, z = project(v.cameras, v.points)
    dilated = np.stack([cv2.dilate(m.astype(np.uint8), np.ones((3, 3), np.uint8)) for m in v.masks]) > 0
    inside = (uv > 0).all(-1) & (uv < 160).all(-1) & (z > 0)
    assert inside.mean() > 0.9
    n, m = np.nonzero(inside)
    cols, rows = np.floor(uv[n, m]).astype(int).T
    assert dilated[n, rows, cols].mean() > 0.995
    # back-project pixel centres (j + 0.5, i + 0.5) with the depth: the points are on the surface, so
    # the renders use exactly the K convention (a half-pixel shift would put them ~1e-2 off)
    mesh = o3d.t.geometry.RaycastingScene()
    mesh.add_triangles(o3d.core.Tensor(scene.mesh.vertices.astype(np.float32)),
                       o3d.core.Tensor(scene.mesh.faces.astype(np.uint32)))
    for i in range(len(v.images)):
        rows, cols = np.nonzero(v.masks[i])
        pix = np.stack([cols + 0.5, rows + 0.5, np.ones(len(rows))])
        x_cam = np.linalg.inv(v.cameras.K[i]) @ pix * v.depths[i, rows, cols]
        world = (v.cameras.R[i].T @ (x_cam - v.cameras.t[i][:, None])).T
        dist = mesh.compute_distance(o3d.core.Tensor(world.astype(np.float32))).numpy()
        assert np.median(dist) < 2e-5 and np.quantile(dist, 0.99) < 2e-4


def test_symmetric_fraction():
    flags = [build_scene(seed).mesh.symmetric for seed in range(120)]
    assert 0.04 < np.mean(flags) < 0.25


def test_epipolar_constraint_of_written_cameras(tmp_path):
    seed = rich_seed()
    (folder,) = synth.main(tmp_path / "out", scenes=1, views=36, seed=seed, size=320, rig="turntable")
    scene = read_transforms(folder / "transforms.json")
    medians, wrong = [], []
    for i, j in [(0, 1), (5, 6), (12, 13)]:
        matches = sift_matches(scene.images[i], scene.images[j])
        err = epipolar_errors(scene, i, j, matches=matches)
        assert len(err) >= 12, f"too few RANSAC-consistent matches for pair {i}, {j}"
        medians.append(np.median(err))
        # the same matches under camera j pitched by 2 degrees (about its own x axis: across the roughly
        # horizontal epipolar lines of a turntable)
        R = scene.cameras.R.copy()
        R[j] = Rotation.from_rotvec([np.radians(2.0), 0.0, 0.0]).as_matrix() @ R[j]
        bad = Scene(Cameras(R, scene.cameras.t, scene.cameras.K, scene.cameras.sizes), scene.images)
        wrong.append(np.median(epipolar_errors(bad, i, j, matches=matches)))
    print(f"seed {seed}: epipolar medians {np.round(medians, 3)} px, 2-deg perturbed {np.round(wrong, 2)} px")
    assert max(medians) < 1.0
    assert min(wrong) > 3 * max(medians) and min(wrong) > 1.0


def test_cli_writes_the_layout_and_refuses_to_overwrite(tmp_path):
    out = tmp_path / "synth"
    args = ["synth", "-o", str(out), "--scenes", "2", "--views", "3", "--seed", "7", "--size", "64"]
    assert cli.main(args) == 0
    assert sorted(p.name for p in out.iterdir()) == ["scene_000007", "scene_000008"]
    folder = out / "scene_000008"
    names = sorted(p.name for p in (folder / "images").iterdir())
    assert names == ["000.png", "001.png", "002.png"] == sorted(p.name for p in (folder / "masks").iterdir())
    assert (folder / "sparse_pc.ply").is_file()
    expected = synthesize(8, 3, size=64)
    masks = np.stack([cv2.imread(str(folder / "masks" / n), cv2.IMREAD_UNCHANGED) > 0 for n in names])
    images = np.stack([cv2.imread(str(folder / "images" / n))[..., ::-1] for n in names])
    assert np.array_equal(masks, expected.masks) and np.array_equal(images, expected.images)
    boxes = json.loads((folder / "bboxes.json").read_text())
    assert boxes == mask_boxes(masks).astype(int).tolist()
    scene = read_transforms(folder / "transforms.json")
    assert [p.name for p in scene.images] == names and [p.name for p in scene.masks] == names
    assert np.allclose(scene.cameras.K, expected.cameras.K, atol=1e-9)
    assert np.allclose(scene.cameras.R, expected.cameras.R, atol=1e-9)
    assert np.allclose(scene.cameras.t, expected.cameras.t, atol=1e-9)
    assert scene.extra["transforms"]["rayinit_synthetic"]["seed"] == 8
    stamp = (folder / "images" / "000.png").stat().st_mtime_ns
    assert cli.main(["synth", "-o", str(out), "--scenes", "1", "--views", "2", "--size", "64"]) == 2
    with pytest.raises(FileExistsError):
        synth.main(out, scenes=1, views=2, seed=0, size=64)
    assert (folder / "images" / "000.png").stat().st_mtime_ns == stamp
    synth.main(out, scenes=1, views=2, seed=0, size=64, overwrite=True)
    assert sorted(p.name for p in out.iterdir()) == ["scene_000000"]


def test_photo_textures_when_photos_exist(shared_data):
    photos = f"{shared_data}/train_real/user_*/images"
    a, b = synthesize(3, 2, size=96, photo_dir=photos), synthesize(3, 2, size=96, photo_dir=photos)
    assert a.images.tobytes() == b.images.tobytes()
    metas = [build_scene(seed, photos).describe() for seed in range(12)]
    assert any("photo" in p for m in metas for p in m["parts"])
    assert any(m["background"] == "photo" for m in metas)
