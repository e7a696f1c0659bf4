"""``rayinit synth --mesh FILE`` (rayinit.synth, rayinit.data.user_mesh): a user's mesh with exact cameras.

The written cameras (read back with ``rayinit.io.read_scene``, world-to-camera OpenCV) must project the
mesh, mapped by the recorded normalisation, exactly onto the rendered masks.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image

from rayinit import cli, synth
from rayinit.io import read_scene

trimesh = pytest.importorskip("trimesh")
SIZE = 64
KERNEL = np.ones((3, 3), np.uint8)


def box_file(folder: Path, ext: str) -> tuple[Path, np.ndarray]:
    """An off-centre, turned 4 x 2 x 1 box written as ``box.<ext>``; its vertices in file units."""
    box = trimesh.creation.box(extents=(4.0, 2.0, 1.0))
    box.apply_transform(trimesh.transformations.rotation_matrix(0.4, (1.0, 2.0, 0.5)))
    box.apply_translation((10.0, -3.0, 4.0))
    path = folder / f"box.{ext}"
    box.export(path)
    return path, np.asarray(box.vertices)


def read_back(folder: Path) -> tuple:
    """Scene cameras, masks (N, H, W) bool, images (N, H, W, 3) and the "rayinit_synthetic" description."""
    scene = read_scene(folder)
    masks = np.stack([cv2.imread(str(p), cv2.IMREAD_UNCHANGED) > 0 for p in scene.masks])
    images = np.stack([cv2.imread(str(p))[..., ::-1] for p in scene.images])
    return scene.cameras, masks, images, scene.extra["transforms"]["rayinit_synthetic"]


def to_scene_units(x_file: np.ndarray, meta: dict) -> np.ndarray:
    """File coordinates -> the scene's world: X = scale (X_file - centre), then the upright turn if any."""
    x = meta["mesh"]["scale"] * (x_file - np.asarray(meta["mesh"]["centre"]))
    if "object_to_world" in meta:
        pose = meta["object_to_world"]
        x = x @ np.asarray(pose["rotation"]).T + np.asarray(pose["translation"])
    return x


def project(cams, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera OpenCV cameras, points (M, 3) -> pixels (N, M, 2) and depths (N, M)."""
    xc = np.einsum("nij,mj->nmi", cams.R, x) + cams.t[:, None]
    uvw = np.einsum("nij,nmj->nmi", cams.K, xc)
    return uvw[..., :2] / uvw[..., 2:], xc[..., 2]


@pytest.mark.parametrize(("ext", "style"), [("ply", "floating"), ("obj", "floating"), ("stl", "capture")])
def test_written_cameras_project_the_mesh_onto_its_masks(tmp_path, ext, style):
    path, vertices = box_file(tmp_path, ext)
    (folder,) = synth.main(tmp_path / "out", scenes=1, views=3, seed=4, size=SIZE, mesh=path, style=style)
    cams, masks, _, meta = read_back(folder)
    assert meta["mesh"]["file"] == path.name and meta["mesh"]["faces"] == 12
    surface = np.concatenate([vertices, trimesh.sample.sample_surface(trimesh.load(path), 3000, seed=0)[0]])
    x = to_scene_units(surface, meta)
    assert np.isclose(np.linalg.norm(x[:8], axis=1).max(), 1.0)  # the unit scale (a box: centred at 0)
    uv, z = project(cams, x)
    assert (z > 0).all() and ((uv > 0) & (uv < SIZE)).all()
    for i, mask in enumerate(masks):
        col, row = np.floor(uv[i]).astype(int).T
        seen = cv2.dilate(mask.astype(np.uint8), KERNEL)[row, col] > 0  # every surface point on the mask
        assert seen.all() if style == "floating" else seen.mean() > 0.9  # (capture: props may hide a part)
        hull = np.zeros_like(mask, np.uint8)  # a box's silhouette is the hull of its projected corners
        corners = cv2.convexHull(np.round((uv[i, :8] - 0.5) * 16).astype(np.int32))  # pixel index units
        cv2.fillConvexPoly(hull, corners, 1, shift=4)
        assert not (mask & ~cv2.dilate(hull, KERNEL).astype(bool)).any()
        if style == "floating":
            assert not (cv2.erode(hull, KERNEL).astype(bool) & ~mask).any()


def test_colours_from_texture_vertex_colours_or_plain(tmp_path):
    ico = trimesh.creation.icosphere(subdivisions=2, radius=3.0)
    ico.visual.vertex_colors = np.tile([255, 0, 0, 255], (len(ico.vertices), 1)).astype(np.uint8)
    ico.export(tmp_path / "red.ply")
    cube = trimesh.creation.box()
    uv = np.stack([np.where(cube.vertices[:, 0] > 0, 0.75, 0.25), np.full(8, 0.5)], axis=1)
    texture = np.zeros((4, 4, 3), np.uint8)
    texture[:, :2], texture[:, 2:] = (255, 0, 0), (0, 0, 255)  # left half red, right half blue
    cube.visual = trimesh.visual.TextureVisuals(uv=uv, image=Image.fromarray(texture))
    cube.export(tmp_path / "tex.glb")
    trimesh.creation.box().export(tmp_path / "plain.obj")
    rgb = {}
    for name in ("red.ply", "tex.glb", "plain.obj"):
        (folder,) = synth.main(tmp_path / name.split(".")[0], 1, 3, seed=1, size=48, mesh=tmp_path / name)
        _, masks, images, meta = read_back(folder)
        rgb[meta["mesh"]["colour"]] = images[masks].astype(float) + 1.0
    red, tex, plain = rgb["vertex colours"], rgb["texture"], rgb["plain"]
    assert (red[:, 0] > 3 * red[:, 1:].max(axis=1)).mean() > 0.9  # (highlights are the light's colour)
    assert (tex[:, 0] > 3 * tex[:, 2]).mean() > 0.05 and (tex[:, 2] > 3 * tex[:, 0]).mean() > 0.05
    assert (plain.max(axis=1) < 1.5 * plain.min(axis=1)).mean() > 0.95  # grey (a light's tint at most)


def test_unusable_mesh_files_are_one_line_errors(tmp_path, capsys):
    trimesh.PointCloud(np.random.default_rng(0).random((20, 3))).export(tmp_path / "points.ply")
    (tmp_path / "garbage.ply").write_bytes(b"ply\nformat nonsense\n\x00\x01")
    cases = {"missing.obj": "no such file", "garbage.ply": "trimesh cannot read it", "points.ply": "no faces"}
    for name, message in cases.items():
        out = tmp_path / "out"
        assert cli.main(["synth", "-o", str(out), "--mesh", str(tmp_path / name)]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("rayinit synth: error: --mesh ") and message in err and "\n" not in err
        assert not out.exists()
    with pytest.raises(SystemExit):
        cli.main(["synth", "--help"])
    assert "--mesh FILE" in capsys.readouterr().out
