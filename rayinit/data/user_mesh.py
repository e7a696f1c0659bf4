"""A user's mesh file as the object of a synthetic scene (``rayinit synth --mesh FILE``).

Read with trimesh (any format it loads: .obj, .ply, .glb / .gltf, .stl, .off, ...; a scene of several
meshes is concatenated), then normalised to the procedural objects' unit scale (``rayinit.data.shapes``):
centred on the bounding-box centre of its vertices and scaled so that the farthest vertex is at distance 1,

    X_unit = scale * (X_file - centre),    so    X_file = X_unit / scale + centre,

in the file's own axes (not turned). Cameras and surface points of the scene are in these units; ``meta``
records ``centre`` and ``scale``. Colour: the file's image texture (nearest texel at the interpolated texture
coordinates), else its vertex or face colours (interpolated over each face), else its material's colour
where it has one, else plain light grey. Shading normals: the procedural objects' area-weighted vertex
normals (``shapes.vertex_normals``) after trimesh's ``smooth_shade`` has split the faces apart at edges
sharper than 20 degrees (so a box has flat sides and sharp edges).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rayinit.data.shapes import ObjectMesh, vertex_normals
from rayinit.data.textures import Flat, Material, channel_planes

PLAIN_GREY = 0.7  # albedo of a mesh without texture or colours


class VertexColors(Material):
    """Per-vertex RGB in [0, 1] carried as the texture coordinates (so interpolated over each face)."""

    name = "vertex colours"

    def albedo(self, p, n):
        return np.asarray(p, np.float32)


class UVTexture(Material):
    """An image texture: nearest texel at texture coordinates (u, v, 0), v up (OBJ / trimesh), repeated."""

    name = "texture"

    def __init__(self, image: np.ndarray) -> None:
        self.planes = channel_planes(image)

    def albedo(self, p, n):
        _, h, w = self.planes.shape
        u, v = np.mod(p[0], 1.0), 1.0 - np.mod(p[1], 1.0)
        flat = np.minimum((v * h).astype(np.int32), h - 1) * w + np.minimum((u * w).astype(np.int32), w - 1)
        return self.planes.reshape(3, -1)[:, flat]


@dataclass
class UserMesh:
    """The normalised object (one part), its material and a JSON-serialisable description ``meta``."""

    mesh: ObjectMesh
    material: Material
    meta: dict


def load_mesh(path: str | Path) -> UserMesh:
    """Read and normalise a mesh file (module docstring). Raises FileNotFoundError for a missing file and
    ValueError for a file trimesh cannot read, one without faces or with non-finite or coincident vertices."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"--mesh {path}: no such file")
    import trimesh  # here: the procedural scenes render where trimesh is not installed

    try:
        loaded = trimesh.load(path, force="mesh")
    except Exception as err:  # trimesh raises many kinds for files it cannot parse
        first = str(err).splitlines()[0] if str(err) else ""
        raise ValueError(f"--mesh {path}: trimesh cannot read it ({type(err).__name__}: {first})") from err
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise ValueError(f"--mesh {path}: no faces to render (a point cloud, or an empty or unreadable mesh)")
    loaded.remove_unreferenced_vertices()
    v = np.asarray(loaded.vertices, np.float64)
    if not np.isfinite(v).all():
        raise ValueError(f"--mesh {path}: vertices with NaN or Inf coordinates")
    centre = (v.min(axis=0) + v.max(axis=0)) / 2
    radius = float(np.linalg.norm(v - centre, axis=1).max())
    if not radius > 0:
        raise ValueError(f"--mesh {path}: all vertices coincide")
    meta = {"file": path.name, "vertices": len(v), "faces": len(loaded.faces)}
    loaded = trimesh.graph.smooth_shade(loaded)  # faces split apart at edges sharper than 20 degrees
    v = (np.asarray(loaded.vertices, np.float64) - centre) / radius
    faces = np.asarray(loaded.faces, np.int32)
    tex, material, colour = _appearance(loaded.visual, v)
    normals = vertex_normals(v, faces)
    mesh = ObjectMesh(vertices=v, faces=faces, normals=normals, tex=tex, tex_normals=normals,
                      face_part=np.zeros(len(faces), np.int32), parts=[path.name], symmetric=False)
    meta |= {"colour": colour, "centre": centre.tolist(), "scale": 1.0 / radius,
             "normalisation": "X = scale * (X_file - centre): bounding-box centre at 0, farthest vertex at 1"}
    return UserMesh(mesh, material, meta)


def _appearance(visual: Any, v: np.ndarray) -> tuple[np.ndarray, Material, str]:
    """Texture coordinates (V, 3) float32, material and colour kind of a trimesh ``visual`` (see module)."""
    if getattr(visual, "kind", None) == "texture":
        material = visual.material
        simple = material.to_simple() if hasattr(material, "to_simple") else material
        image = getattr(simple, "image", None)
        if image is not None and visual.uv is not None and len(visual.uv) == len(v):
            rgb = np.asarray(image.convert("RGB"), np.float32) / 255.0
            uv = np.asarray(visual.uv, np.float32)
            return np.column_stack([uv, np.zeros(len(uv), np.float32)]), UVTexture(rgb), "texture"
        return v.astype(np.float32), Flat(np.asarray(material.main_color[:3], np.float32) / 255.0), "material"
    if getattr(visual, "kind", None) in ("vertex", "face"):
        return np.asarray(visual.vertex_colors[:, :3], np.float32) / 255.0, VertexColors(), "vertex colours"
    return v.astype(np.float32), Flat(np.full(3, PLAIN_GREY, np.float32)), "plain"
