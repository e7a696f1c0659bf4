"""Reading and writing camera files: nerfstudio / instant-ngp transforms.json, COLMAP, LLFF, cameras.json.

``read_scene`` detects the kind; ``write_scene`` writes transforms.json (a ``.json`` path) or a COLMAP
model folder. Every writer is atomic and refuses to replace an existing output without ``overwrite``.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from rayinit.io.atomic import atomic_output, atomic_write_bytes, atomic_write_text, check_writable
from rayinit.io.camerasjson import read_cameras_json, write_cameras_json
from rayinit.io.colmap import read_colmap, reconstruction_to_scene, scene_to_reconstruction, write_colmap
from rayinit.io.llff import read_llff, write_llff
from rayinit.io.nerfstudio import read_transforms, write_transforms
from rayinit.scene import Scene

__all__ = [
    "atomic_output", "atomic_write_bytes", "atomic_write_text", "check_writable", "detect_kind",
    "read_cameras_json", "read_colmap", "read_llff", "read_ply", "read_scene", "read_transforms",
    "reconstruction_to_scene", "scene_to_reconstruction", "write_cameras_json", "write_colmap",
    "write_llff", "write_ply", "write_scene", "write_transforms",
]

KINDS = ("transforms", "cameras_json", "llff", "colmap")


def _json_kind(path: Path) -> str:
    """'cameras_json' for rayinit/train_real cameras.json files, else 'transforms'."""
    if path.name == "cameras.json":
        return "cameras_json"
    with open(path, "rb") as f:
        head = f.read(4096)
    return "cameras_json" if b'"convention"' in head and b'"transform_matrix"' not in head else "transforms"


def detect_kind(path: str | os.PathLike) -> tuple[str, Path]:
    """The kind of camera file at ``path`` (one of KINDS) and the file or folder to read it from."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist")
    if path.is_file():
        if path.suffix.lower() == ".json":
            return _json_kind(path), path
        if path.name == "poses_bounds.npy":
            return "llff", path.parent
        if path.name in ("cameras.bin", "cameras.txt", "images.bin", "images.txt"):
            return "colmap", path.parent
        raise ValueError(f"{path}: unknown camera file (expected .json, poses_bounds.npy or a COLMAP model)")
    looked = {
        "transforms.json": "transforms", "cameras.json": "cameras_json", "poses_bounds.npy": "llff",
        "cameras.bin": "colmap", "cameras.txt": "colmap", "sparse/0/cameras.bin": "colmap",
        "sparse/0/cameras.txt": "colmap", "sparse/cameras.bin": "colmap", "sparse/cameras.txt": "colmap",
    }
    for name, kind in looked.items():
        if (path / name).is_file():
            return kind, (path / name if kind in ("transforms", "cameras_json") else path)
    raise ValueError(f"{path}: no camera file found; looked for {', '.join(looked)}")


def read_scene(path: str | os.PathLike, image_root: str | os.PathLike | None = None) -> Scene:
    """Read cameras of any supported kind (see ``detect_kind``) into a Scene (internal convention).

    ``image_root`` applies to COLMAP models only (where their image names are relative to).
    """
    kind, where = detect_kind(path)
    if kind == "transforms":
        return read_transforms(where)
    if kind == "cameras_json":
        return read_cameras_json(where)
    if kind == "llff":
        return read_llff(where)
    return read_colmap(where, image_root=image_root)


def write_scene(
    scene: Scene, path: str | os.PathLike, overwrite: bool = False, text: bool = False,
    image_root: str | os.PathLike | None = None,
) -> Path:
    """Write ``scene`` as nerfstudio transforms.json (``path`` ends in .json) or a COLMAP model folder
    (binary, or text with ``text``). Returns the path written."""
    path = Path(path)
    if path.suffix.lower() == ".json":
        write_transforms(scene, path, overwrite=overwrite)
    else:
        write_colmap(scene, path, image_root=image_root, text=text, overwrite=overwrite)
    return path


def write_ply(
    path: str | os.PathLike, points: np.ndarray, colors: np.ndarray | None = None, overwrite: bool = True
) -> Path:
    """Write points (M, 3) and optional uint8 colours (M, 3) as a binary little-endian PLY (float64 xyz),
    atomically (numpy only: importing a mesh library would cost a run more than the file)."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    fields = [("x", "<f8"), ("y", "<f8"), ("z", "<f8")]
    if colors is not None:
        colors = np.asarray(colors).reshape(-1, 3)
        if len(colors) != len(points):
            raise ValueError(f"{len(colors)} colours for {len(points)} points")
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    rows = np.empty(len(points), dtype=fields)
    for k, axis in enumerate("xyz"):
        rows[axis] = points[:, k]
    if colors is not None:
        for k, channel in enumerate(("red", "green", "blue")):
            rows[channel] = np.clip(colors[:, k], 0, 255)
    kinds = {"<f8": "double", "u1": "uchar"}
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(points)}",
              *(f"property {kinds[kind]} {name}" for name, kind in fields), "end_header"]
    with atomic_output(path, overwrite=overwrite) as tmp:
        with open(tmp, "wb") as f:
            f.write(("\n".join(header) + "\n").encode("ascii"))
            f.write(rows.tobytes())
    return Path(path)


def read_ply(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray | None]:
    """Read a PLY point cloud -> points (M, 3) float64 and colours (M, 3) uint8 or None."""
    import open3d as o3d

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: PLY file not found")
    cloud = o3d.io.read_point_cloud(str(path), format="ply")
    points = np.asarray(cloud.points, dtype=np.float64).copy()
    if len(points) == 0 and path.stat().st_size > 0 and b"element vertex 0" not in path.read_bytes()[:512]:
        raise ValueError(f"{path}: not a readable PLY point cloud")
    colors = None
    if cloud.has_colors():
        colors = np.clip(np.round(np.asarray(cloud.colors) * 255.0), 0, 255).astype(np.uint8)
    return points, colors
