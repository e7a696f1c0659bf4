"""The torch ray caster against open3d's RaycastingScene: raw hits on random rays and whole renders."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from rayinit.data import raycast
from rayinit.data.raycast import INVALID_ID, TorchRaycaster, leaf_slots
from rayinit.data.synthetic import build_scene, synthesize

pytest.importorskip("open3d")
from rayinit.data.raycast import Open3dRaycaster  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def random_rays(rng: np.random.Generator, m: int) -> np.ndarray:
    """Rays from a shell around the origin towards points near it, with unnormalised directions."""
    origins = rng.normal(size=(m, 3)) * 3
    targets = rng.normal(size=(m, 3)) * 0.3
    dirs = (targets - origins) * rng.uniform(0.5, 2.0, (m, 1))
    return np.concatenate([origins, dirs], axis=1).astype(np.float32)


@pytest.mark.parametrize("seed", [0, 3])
def test_hits_match_open3d_on_random_rays(seed):
    mesh = build_scene(seed).mesh
    rays = random_rays(np.random.default_rng(seed), 4000)
    ours = TorchRaycaster(mesh.vertices, mesh.faces, "cpu").cast_rays(rays)
    ref = Open3dRaycaster(mesh.vertices, mesh.faces).cast_rays(rays)
    assert {k: v.dtype for k, v in ours.items()} == {k: v.dtype for k, v in ref.items()}
    hit, ref_hit = np.isfinite(ours["t_hit"]), np.isfinite(ref["t_hit"])
    assert 0.3 < hit.mean() < 0.95 and (hit != ref_hit).mean() <= 1e-3
    both = hit & ref_hit
    same = both & (ours["primitive_ids"] == ref["primitive_ids"])
    assert same.sum() >= 0.995 * both.sum()  # the rest: rays through shared edges
    np.testing.assert_allclose(ours["t_hit"][both], ref["t_hit"][both], rtol=1e-3, atol=1e-4)
    np.testing.assert_allclose(ours["primitive_uvs"][same], ref["primitive_uvs"][same], atol=2e-3)
    np.testing.assert_allclose(ours["primitive_normals"][same], ref["primitive_normals"][same], atol=1e-4)
    miss = ~hit
    assert (ours["primitive_ids"][miss] == INVALID_ID).all()
    assert not ours["primitive_uvs"][miss].any() and not ours["primitive_normals"][miss].any()
    occluded = TorchRaycaster(mesh.vertices, mesh.faces, "cpu").test_occlusions(rays)
    assert occluded.dtype == bool and (occluded == hit).all()


def test_conventions_on_one_triangle():
    """Barycentric (u, v) weights v1 and v2, the normal is (v1 - v0) x (v2 - v0), t is in units of the
    direction's length, a hit at t = 0 counts, rays along the axes work, and an empty batch is fine."""
    v = np.array([[0, 0, 0], [0, 1, 0], [1, 0, 0]], np.float32)  # clockwise seen from +z: normal -z
    f = np.array([[0, 1, 2]])
    rays = np.array([[0.2, 0.3, 1, 0, 0, -2], [0.2, 0.3, -1, 0, 0, 1], [0.2, 0.3, 0, 0, 0, 1],
                     [2, 2, 1, 0, 0, -1], [0.2, 0.3, 1, 0, 0, 1]], np.float32)
    for caster in (TorchRaycaster(v, f, "cpu"), Open3dRaycaster(v, f)):
        h = caster.cast_rays(rays)
        np.testing.assert_allclose(h["t_hit"], [0.5, 1, 0, np.inf, np.inf], atol=1e-6)
        np.testing.assert_allclose(h["primitive_uvs"][:3], [[0.3, 0.2]] * 3, atol=1e-6)
        np.testing.assert_allclose(h["primitive_normals"][:3], [[0, 0, -1]] * 3, atol=1e-6)
        assert h["primitive_ids"].tolist() == [0, 0, 0, INVALID_ID, INVALID_ID]
        empty = caster.cast_rays(np.zeros((0, 6), np.float32))
        assert {k: x.shape[0] for k, x in empty.items()} == dict.fromkeys(h, 0)


def test_leaf_slots_hold_every_face_once():
    for n in (1, 2, 5, 17, 1000):
        slots = leaf_slots(np.random.default_rng(n).normal(size=(n, 3)), 4)
        assert len(slots) == 2 ** int(np.ceil(np.log2(max(1, -(-n // 4)))))
        assert sorted(slots[slots >= 0].tolist()) == list(range(n))


@pytest.mark.parametrize(("seed", "style"), [(0, "floating"), (1, "floating"), (4, "floating"),
                                           (2, "capture")])
def test_renders_match_open3d(seed, style, monkeypatch):
    views = {}
    for backend in ("open3d", "torch"):
        monkeypatch.setenv(raycast.BACKEND_ENV, backend)
        monkeypatch.setenv(raycast.DEVICE_ENV, "cpu")
        assert raycast.backend_name() == backend
        views[backend] = synthesize(seed, 3, size=64, style=style)
    a, b = views["open3d"], views["torch"]
    assert (a.masks != b.masks).mean() <= 2e-3
    np.testing.assert_array_equal(a.cameras.R, b.cameras.R)
    both = a.masks & b.masks
    diff = np.abs(a.images.astype(int) - b.images.astype(int)).max(axis=-1)
    assert (diff[~a.masks & ~b.masks] == 0).all()
    assert diff[both].mean() < 0.5 and (diff[both] > 8).mean() < 2e-3  # shadow and face edges
    assert (np.abs(a.depths - b.depths)[both] > 1e-4 * a.depths[both]).mean() < 1e-3


def test_backend_choice(monkeypatch):
    monkeypatch.setenv(raycast.BACKEND_ENV, "embree")
    with pytest.raises(ValueError, match="RAYINIT_RAYCASTER"):
        build_scene(0)
    monkeypatch.setenv(raycast.BACKEND_ENV, "torch")
    assert isinstance(build_scene(0).raycaster, TorchRaycaster)
    monkeypatch.delenv(raycast.BACKEND_ENV)
    assert raycast.backend_name() == "open3d"


def test_synthetic_renders_without_open3d():
    code = ("import sys\n"
            "from rayinit.data import raycast, synthetic\n"
            "assert raycast.backend_name() == 'torch'\n"
            "assert synthetic.synthesize(0, 2, size=32).masks.any() and 'open3d' not in sys.modules\n")
    env = {**os.environ, "PYTHONPATH": f"{REPO}:{REPO / 'tests' / 'blocked'}", "BLOCKED_IMPORTS": "open3d",
           "OMP_NUM_THREADS": "1"}
    env.pop(raycast.BACKEND_ENV, None)
    subprocess.run([sys.executable, "-c", code], cwd=REPO, check=True, timeout=120, env=env)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    mesh = build_scene(2).mesh
    rays = random_rays(np.random.default_rng(2), 4000)
    cpu = TorchRaycaster(mesh.vertices, mesh.faces, "cpu").cast_rays(rays)
    gpu = TorchRaycaster(mesh.vertices, mesh.faces, "cuda").cast_rays(rays)
    assert (np.isfinite(cpu["t_hit"]) == np.isfinite(gpu["t_hit"])).mean() > 0.999
    assert (cpu["primitive_ids"] == gpu["primitive_ids"]).mean() > 0.995
