"""rayinit.data.shapes against trimesh: the hand-written normals and surface samples equal trimesh's bitwise.

They stay hand-written because the synthetic scenes are rendered where trimesh is not installed (the device
machine's training, ``rayinit.device_train``); these tests pin them to trimesh's definitions.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rayinit.data import capture, shapes, synthetic

trimesh = pytest.importorskip("trimesh")
REPO = Path(__file__).resolve().parents[1]
SEEDS = (0, 1, 2, 5, 8)


def meshes() -> list[tuple[np.ndarray, np.ndarray]]:
    """(vertices, faces) of the seeds' objects, of one part and of one upright (capture) object."""
    out = []
    for seed in SEEDS:
        m = synthetic._object_and_look(seed, None)[0]
        out.append((m.vertices, m.faces))
    up = capture.upright(synthetic._object_and_look(10, None)[0], np.random.default_rng([10, 3]))
    part = shapes.make_primitive("torus", np.random.default_rng(0))
    return [*out, (up.vertices, up.faces), (part.vertices, part.faces)]


def face_vectors(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """(v1 - v0) x (v2 - v0) per face: the area-weighted face normals shapes uses."""
    return np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])


def test_vertex_normals_are_trimesh_area_weighted_mean_bit_for_bit():
    for v, f in meshes():
        ours = shapes.vertex_normals(v, f)
        theirs = trimesh.geometry.mean_vertex_normals(len(v), f, face_vectors(v, f)).astype(np.float32)
        assert np.array_equal(ours, theirs)
    # Trimesh.vertex_normals is another definition (angle-weighted): not a drop-in replacement
    v, f = meshes()[0]
    angle = trimesh.Trimesh(v, f, process=False).vertex_normals
    assert np.abs(angle - shapes.vertex_normals(v, f)).max() > 1e-3


def test_sample_surface_uses_trimesh_areas_and_barycentric_points_bit_for_bit():
    for seed in SEEDS:
        mesh = synthetic._object_and_look(seed, None)[0]
        points, face, bary = shapes.sample_surface(mesh, np.random.default_rng([seed, 2]), 512)
        v, f = mesh.vertices, mesh.faces
        area = trimesh.triangles.area(crosses=face_vectors(v, f))
        rng = np.random.default_rng([seed, 2])  # the same draws, with trimesh's areas
        assert np.array_equal(rng.choice(len(f), size=512, p=area / area.sum()), face)
        assert np.array_equal(trimesh.triangles.barycentric_to_points(v[f[face]], bary), points)
        assert np.allclose(bary.sum(axis=1), 1.0) and (bary >= 0).all()


def test_synthetic_scenes_render_without_trimesh():
    code = ("import sys\nfrom rayinit.data import synthetic\n"
            "assert synthetic.synthesize(0, 2, size=32).masks.any() and 'trimesh' not in sys.modules\n")
    env = {**os.environ, "PYTHONPATH": f"{REPO}:{REPO / 'tests' / 'blocked'}", "BLOCKED_IMPORTS": "trimesh",
           "OMP_NUM_THREADS": "1"}
    subprocess.run([sys.executable, "-c", code], cwd=REPO, check=True, timeout=120, env=env)
