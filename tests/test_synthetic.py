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
from scipy.spatial import Delaunay
from scipy.spatial.transform import Rotation

from rayinit import cli, synth
from rayinit.data import STYLES
from rayinit.data.synthetic import RIGS, build_capture_scene, build_scene, limit_arc, mask_boxes, synthesize
from rayinit.epipolar import epipolar_errors, opencv_sift_matches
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


@pytest.mark.parametrize("style", STYLES)
def test_epipolar_constraint_of_written_cameras(tmp_path, style):
    seed = rich_seed()
    (folder,) = synth.main(tmp_path / "out", scenes=1, views=36, seed=seed, size=320, rig="turntable",
                           style=style)
    scene = read_transforms(folder / "transforms.json")
    medians, wrong = [], []
    for i, j in [(0, 1), (5, 6), (12, 13)]:
        matches = opencv_sift_matches(scene.images[i], scene.images[j])
        err = epipolar_errors(scene, i, j, matches=matches)
        assert len(err) >= 12, f"too few RANSAC-consistent matches for pair {i}, {j}"
        medians.append(np.median(err))
        # the same matches under camera j pitched by 2 degrees (about its own x axis: across the roughly
        # horizontal epipolar lines of a turntable); with t kept that turns it about the world origin (the
        # object centre), in the capture style about its own centre (its matches lie on the object and room)
        R, t = scene.cameras.R.copy(), scene.cameras.t.copy()
        R[j] = Rotation.from_rotvec([np.radians(2.0), 0.0, 0.0]).as_matrix() @ R[j]
        if style == "capture":
            t[j] = -R[j] @ scene.cameras.centers[j]
        bad = Scene(Cameras(R, t, scene.cameras.K, scene.cameras.sizes), scene.images)
        wrong.append(np.median(epipolar_errors(bad, i, j, matches=matches)))
    print(f"{style} seed {seed}: epipolar medians {np.round(medians, 3)} px, 2-deg perturbed "
          f"{np.round(wrong, 2)} px")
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


# ---------------------------------------------------------------- the "capture" style


def world_points(cams: Cameras, i: int, depth: np.ndarray) -> np.ndarray:
    """Every pixel centre of view i back-projected with its depth -> world points (H, W, 3)."""
    h, w = depth.shape
    rows, cols = np.mgrid[0:h, 0:w]
    pix = np.stack([cols.ravel() + 0.5, rows.ravel() + 0.5, np.ones(h * w)])
    x_cam = np.linalg.inv(cams.K[i]) @ pix * depth.ravel()
    return (cams.R[i].T @ (x_cam - cams.t[i][:, None])).T.reshape(h, w, 3)


def bilinear(values: np.ndarray, where: np.ndarray, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``values`` (H, W) interpolated at pixel coordinates uv (M, 2) (pixel centres at k + 0.5), and
    whether all four neighbours lie in ``where`` (H, W) bool."""
    h, w = values.shape
    x, y = uv[:, 0] - 0.5, uv[:, 1] - 0.5
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    ok = (x0 >= 0) & (y0 >= 0) & (x0 < w - 1) & (y0 < h - 1)
    x0, y0, fx, fy = np.clip(x0, 0, w - 2), np.clip(y0, 0, h - 2), x - np.floor(x), y - np.floor(y)
    corners = [(y0, x0, (1 - fx) * (1 - fy)), (y0, x0 + 1, fx * (1 - fy)), (y0 + 1, x0, (1 - fx) * fy),
               (y0 + 1, x0 + 1, fx * fy)]
    value = sum(values[r, c] * wt for r, c, wt in corners)
    for r, c, _ in corners:
        ok &= where[r, c]
    return value, ok


def raycaster(vertices: np.ndarray, faces: np.ndarray) -> o3d.t.geometry.RaycastingScene:
    """An open3d scene of the triangles, independent of the renderer's."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)),
                        o3d.core.Tensor(faces.astype(np.uint32)))
    return scene


def visible(tris: o3d.t.geometry.RaycastingScene, center: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Whether nothing lies between ``center`` and each of ``points`` (M, 3)."""
    d = points - center
    rays = np.concatenate([np.broadcast_to(center, d.shape), d], axis=1).astype(np.float32)
    return tris.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy() > 1 - 1e-4


def test_capture_style_object_rests_upright_in_a_closed_room():
    for seed in range(5):
        v = synthesize(seed, 5, size=96, style="capture")
        floating = synthesize(seed, 2, size=32)
        assert v.meta["style"] == "capture" and v.meta["background"] == "room"
        assert v.meta["object"] == floating.meta["object"] and v.meta["parts"] == floating.meta["parts"]
        assert v.meta["rig"] in ("handheld", "turntable", "hemisphere")
        assert (v.depths > 0).all()  # every ray meets the room
        assert np.array_equal(v.boxes, mask_boxes(v.masks))
        area = v.masks.mean(axis=(1, 2))
        assert (area > 0.03).all() and (area < 0.9).all()
        scene, cams, _ = build_capture_scene(seed, 5, 96)
        assert np.array_equal(cams.R, v.cameras.R) and np.array_equal(cams.t, v.cameras.t)
        ground = scene.surroundings.ground_z
        verts, faces = scene.mesh.vertices, scene.mesh.faces
        assert verts[:, 2].min() == ground
        assert (cams.centers[:, 2] > ground + 0.1).all()
        # at rest: the centre of mass is above the contact polygon
        tri = verts[faces]
        area_f = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
        com = (area_f[:, None] * tri.mean(axis=1)).sum(axis=0) / area_f.sum()
        contact = verts[verts[:, 2] < ground + 1e-6, :2]
        assert len(contact) >= 3 and Delaunay(contact).find_simplex(com[:2], tol=1e-6) >= 0
        # the room encloses the cameras, table and props; nothing hides the object (its mask is where the
        # object alone would be hit); its light comes from above
        around = scene.surroundings
        room = around.mesh.vertices[around.mesh.faces[around.occluder_faces:]].reshape(-1, 3)
        inside = around.mesh.vertices[around.mesh.faces[:around.occluder_faces]].reshape(-1, 3)
        for x, margin in [(cams.centers, 0.4), (inside, 0.0), (verts, 0.0)]:
            assert (x >= room.min(axis=0) + margin).all() and (x <= room.max(axis=0) - margin).all()
        alone = raycaster(verts, faces)
        for i in range(len(cams)):
            far = world_points(cams, i, np.ones((96, 96))).reshape(-1, 3)  # points at camera depth 1
            rays = np.concatenate([np.broadcast_to(cams.centers[i], far.shape), far - cams.centers[i]], 1)
            hit = np.isfinite(alone.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))["t_hit"].numpy())
            assert np.mean(hit.reshape(96, 96) != v.masks[i]) < 1e-3
        assert scene.light.direction[2] >= np.sin(np.radians(24.9)) and scene.light.shadows
    a, b = synthesize(3, 3, size=64, style="capture"), synthesize(3, 3, size=64, style="capture")
    assert a.images.tobytes() == b.images.tobytes() and a.meta == b.meta


def test_capture_handheld_rig_is_a_partial_arc():
    for seed in range(6):
        cams = synthesize(seed, 6, size=48, style="capture", rig="handheld").cameras
        d = cams.centers / np.linalg.norm(cams.centers, axis=1, keepdims=True)
        azimuth = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
        spread = np.degrees(azimuth.max() - azimuth.min())
        assert 15 < spread < 135, spread
        elevation = np.degrees(np.arcsin(d[:, 2]))
        assert (elevation > 0).all() and np.ptp(elevation) < 35
        z = cams.R[:, 2]  # optical axes: the object centre stays in view; rolls stay small
        assert (np.einsum("ni,ni->n", z, -d) > np.cos(np.radians(20))).all()
        x_up = np.abs(np.einsum("ni,i->n", cams.R[:, 0], [0, 0, 1.0]))
        assert (np.degrees(np.arcsin(x_up)) < 20).all()


def test_max_arc_limits_the_spread_of_views():
    for style, rig in [("floating", "sphere"), ("capture", "handheld"), ("capture", "turntable")]:
        full = synthesize(2, 6, size=48, style=style, rig=rig).cameras.centers
        near = synthesize(2, 6, size=48, style=style, rig=rig, max_arc_deg=20).cameras.centers
        for centers, limit in [(full, 180.0), (near, 20.0)]:
            d = centers / np.linalg.norm(centers, axis=1, keepdims=True)
            angle = np.degrees(np.arccos(np.clip(d @ d[0], -1, 1)))
            assert angle.max() < limit + 3.0  # the look-at jitter moves the centres a little
        assert np.degrees(np.arccos(np.clip(full[1:] @ full[0] / np.linalg.norm(full[1:], axis=1)
                                            / np.linalg.norm(full[0]), -1, 1))).max() > 25
    assert np.array_equal(limit_arc(np.eye(3), 90.0), np.eye(3))
    pulled = limit_arc(np.array([[1.0, 0, 0], [0, 1.0, 0], [-1.0, 0, 0]]), 45.0)
    assert np.allclose(np.degrees(np.arccos(pulled @ pulled[0])), [0, 22.5, 45])


def test_capture_depths_agree_between_views_on_the_ground_and_the_object():
    """Back-projected depths lie on the scene's triangles, and the ground and object points of one view,
    projected into another, meet that view's depths (inverse depth is affine in pixels on a plane, so
    bilinear interpolation of it is exact there); a half-pixel shift of the principal point breaks it."""
    seed, size = 1, 128
    v = synthesize(seed, 3, size=size, style="capture", rig="handheld")
    scene, _, _ = build_capture_scene(seed, 3, size, rig="handheld")
    ground = scene.surroundings.ground_z
    tris = raycaster(*scene.triangles())
    cams, depths = v.cameras, v.depths
    world = [world_points(cams, i, depths[i]) for i in range(3)]
    for i in range(3):
        dist = tris.compute_distance(o3d.core.Tensor(world[i].reshape(-1, 3).astype(np.float32))).numpy()
        rel = dist / depths[i].ravel()
        assert np.median(rel) < 2e-6 and np.quantile(rel, 0.99) < 2e-5
    on_ground = [(np.abs(world[i][..., 2] - ground) < 1e-4) & ~v.masks[i] for i in range(3)]
    assert all(g.mean() > 0.1 for g in on_ground)
    for i, j in [(0, 1), (1, 2), (0, 2)]:
        for region, where in [("ground", on_ground), ("object", v.masks)]:
            points, medians = world[i][where[i]], []
            for shift in (0.0, 0.5):
                K = cams.K.copy()
                K[j, 0, 2] += shift
                uv, z = project(Cameras(cams.R, cams.t, K, cams.sizes), points)
                inv, ok = bilinear(1.0 / depths[j], where[j], uv[j])
                ok &= visible(tris, cams.centers[j], points)
                err = np.abs(inv[ok] * z[j][ok] - 1.0)
                assert ok.sum() > 200, (region, i, j)
                medians.append(np.median(err))
                if region == "ground" and shift == 0:
                    assert np.quantile(err, 0.999) < 1e-5, (i, j)
            print(f"{region} {i} -> {j}: median relative depth error {medians[0]:.1e}, "
                  f"{medians[1]:.1e} with the shift")
            assert medians[0] < (1e-6 if region == "ground" else 3e-4) and medians[1] > 5 * medians[0]
