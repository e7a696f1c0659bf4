"""nerfstudio and instant-ngp / NeRF-synthetic ``transforms.json`` (camera-to-world, OpenGL camera axes).

Intrinsics ``fl_x fl_y cx cy w h`` (global or per frame; pixel centre of the top-left pixel at (0.5, 0.5),
the same as rayinit's) or, for instant-ngp / NeRF-synthetic files, ``camera_angle_x`` / ``camera_angle_y``
with ``w`` / ``h`` read from the image when absent; distortion ``k1 k2 p1 p2`` (OpenCV model).
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from rayinit.conventions import from_opengl_c2w, intrinsics_matrix, to_opengl_c2w
from rayinit.io.atomic import atomic_output, atomic_write_text, check_writable
from rayinit.jsonfile import has_bool, read_json
from rayinit.scene import MAX_SIDE, Cameras, Scene

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".PNG", ".JPG", ".JPEG")
SUPPORTED_MODELS = (None, "OPENCV", "PINHOLE", "SIMPLE_PINHOLE")
INTRINSIC_KEYS = ("fl_x", "fl_y", "cx", "cy", "w", "h", "k1", "k2", "k3", "k4", "p1", "p2",
                  "camera_angle_x", "camera_angle_y")
CORE_KEYS = {"camera_model", "frames", "ply_file_path", *INTRINSIC_KEYS}
SKEW_TOLERANCE_PX = 1e-3


def check_skew(K: np.ndarray, sizes: np.ndarray, what: str) -> None:
    """Raise ValueError where the skew of K (N, 3, 3) moves a pixel of the image by more than 1e-3 px;
    smaller skews are dropped by formats without one (transforms.json, COLMAP)."""
    shift = np.abs(K[:, 0, 1]) * sizes[:, 1] / np.abs(K[:, 1, 1])
    bad = np.flatnonzero(shift > SKEW_TOLERANCE_PX)
    if len(bad):
        raise ValueError(f"{what} cannot store skewed intrinsics (camera {bad[0]}: skew {K[bad[0], 0, 1]})")


def _resolve_image(base: Path, rel: str) -> Path:
    """``base / rel``, trying image suffixes for extension-less NeRF-synthetic paths (``./train/r_0``)."""
    path = Path(os.path.normpath(base / rel))
    if path.exists():
        return path
    for suffix in IMAGE_SUFFIXES:
        candidate = Path(f"{path}{suffix}")
        if candidate.exists():
            return candidate
    return path


def _number(value: Any, what: str) -> float:
    if isinstance(value, bool):
        raise ValueError(f"{what} must be a number, got {str(value).lower()}")
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be a number, got {value!r}") from None
    if not math.isfinite(number):
        raise ValueError(f"{what} is not finite ({value!r})")
    return number


def _pose(frame: dict, what: str) -> np.ndarray:
    """The camera-to-world OpenGL 4x4 of a frame, checked (shape, finite, rigid)."""
    if "transform_matrix" not in frame:
        raise ValueError(f"{what}: missing 'transform_matrix'")
    try:
        if has_bool(frame["transform_matrix"]):
            raise TypeError
        M = np.asarray(frame["transform_matrix"], dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{what}: transform_matrix is not a numeric 4x4 matrix") from None
    if M.shape != (4, 4):
        raise ValueError(f"{what}: transform_matrix must be 4x4, got shape {M.shape}")
    if not np.isfinite(M).all():
        raise ValueError(f"{what}: transform_matrix contains NaN or Inf")
    if not np.allclose(M[3], [0, 0, 0, 1], atol=1e-6):
        raise ValueError(f"{what}: transform_matrix last row must be (0, 0, 0, 1), got {M[3].tolist()}")
    rot = M[:3, :3]
    if not np.allclose(rot.T @ rot, np.eye(3), atol=1e-3) or np.linalg.det(rot) < 0:
        raise ValueError(f"{what}: transform_matrix rotation block is not a rotation")
    return M


def _frame_intrinsics(
    meta: dict, frame: dict, image: Path, what: str
) -> tuple[list[float], list[int], list[float]]:
    """(fx, fy, cx, cy), (w, h), (k1, k2, p1, p2) of one frame: frame keys override the global ones."""

    def get(key: str) -> Any:
        return frame.get(key, meta.get(key))

    w, h = get("w"), get("h")
    if w is None or h is None:
        if not image.is_file():
            raise ValueError(f"{what}: no 'w'/'h' and image {image} not found to read its size")
        with Image.open(image) as img:
            w, h = img.size
    w, h = _number(w, f"{what}: w"), _number(h, f"{what}: h")
    if not (0 < w < MAX_SIDE and 0 < h < MAX_SIDE) or w != int(w) or h != int(h):
        raise ValueError(f"{what}: image size must be integers 1 to {MAX_SIDE - 1}, got w={w}, h={h}")
    if get("fl_x") is not None:
        fx = _number(get("fl_x"), f"{what}: fl_x")
    elif get("camera_angle_x") is not None:
        fx = 0.5 * w / math.tan(0.5 * _number(get("camera_angle_x"), f"{what}: camera_angle_x"))
    else:
        raise ValueError(f"{what}: missing focal length ('fl_x' or 'camera_angle_x')")
    if get("fl_y") is not None:
        fy = _number(get("fl_y"), f"{what}: fl_y")
    elif get("fl_x") is None and get("camera_angle_y") is not None:
        fy = 0.5 * h / math.tan(0.5 * _number(get("camera_angle_y"), f"{what}: camera_angle_y"))
    else:
        fy = fx
    cx = _number(get("cx"), f"{what}: cx") if get("cx") is not None else w / 2.0
    cy = _number(get("cy"), f"{what}: cy") if get("cy") is not None else h / 2.0
    if fx <= 0 or fy <= 0:
        raise ValueError(f"{what}: focal lengths must be positive, got fl_x={fx}, fl_y={fy}")
    for key in ("k3", "k4"):
        if get(key) is not None and _number(get(key), f"{what}: {key}") != 0:
            raise ValueError(f"{what}: distortion {key} != 0 is not supported (only k1 k2 p1 p2)")
    dist = [_number(get(k), f"{what}: {k}") if get(k) is not None else 0.0 for k in ("k1", "k2", "p1", "p2")]
    return [fx, fy, cx, cy], [int(w), int(h)], dist


def _load_json(path: Path) -> dict:
    meta = read_json(path)
    if not isinstance(meta, dict):
        raise ValueError(f"{path}: expected a JSON object at the top level")
    return meta


def read_transforms(path: str | os.PathLike) -> Scene:
    """Read a nerfstudio / instant-ngp transforms.json (file, or folder holding one) -> Scene.

    Poses: camera-to-world OpenGL in the file, internal world-to-camera OpenCV in the Scene.
    Unknown top-level keys (``aabb_scale``, ``applied_transform``, ...) go to ``scene.extra["transforms"]``.
    """
    path = Path(path)
    if path.is_dir():
        path = path / "transforms.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: transforms.json not found")
    meta = _load_json(path)
    base = path.parent
    model = meta.get("camera_model")
    if model not in SUPPORTED_MODELS or meta.get("is_fisheye"):
        raise ValueError(f"{path}: camera_model {model!r} is not supported (only OPENCV and PINHOLE)")
    frames = meta.get("frames")
    if not isinstance(frames, list) or not frames:
        raise ValueError(f"{path}: missing or empty 'frames' list")
    poses, images, masks, params, sizes, dists = [], [], [], [], [], []
    for i, frame in enumerate(frames):
        if not isinstance(frame, dict) or not isinstance(frame.get("file_path"), str):
            raise ValueError(f"{path}: frame {i}: missing 'file_path'")
        what = f"{path}: frame {i} ({frame['file_path']})"
        poses.append(_pose(frame, what))
        images.append(_resolve_image(base, frame["file_path"]))
        mask = frame.get("mask_path")
        masks.append(Path(os.path.normpath(base / mask)) if mask else None)
        p, s, d = _frame_intrinsics(meta, frame, images[-1], what)
        params.append(p)
        sizes.append(s)
        dists.append(d)
    R, t = from_opengl_c2w(np.stack(poses))
    params, dists = np.asarray(params), np.asarray(dists)
    K = intrinsics_matrix(*params.T)
    models = None
    if model == "OPENCV":
        models = ["OPENCV"] * len(frames)
    cameras = Cameras(R, t, K, np.asarray(sizes), dists, models)
    points = colors = None
    if meta.get("ply_file_path"):
        from rayinit.io import read_ply

        points, colors = read_ply(base / meta["ply_file_path"])
    extra = {"transforms": {k: v for k, v in meta.items() if k not in CORE_KEYS and k != "is_fisheye"}}
    return Scene(cameras, images, masks if any(m is not None for m in masks) else None, points, colors, extra)


def relative_path(path: str | os.PathLike, base: Path) -> str:
    """``path`` relative to the folder ``base``, posix; absolute where they share only the root folder."""
    path, base = Path(path).absolute(), base.absolute()
    if Path(os.path.commonpath([path, base])) == Path(path.anchor):
        return path.as_posix()
    return Path(os.path.relpath(path, base)).as_posix()


def json_default(value: Any) -> Any:
    """``json.dumps`` fallback for numpy arrays and scalars and paths (posix)."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return value.as_posix()
    raise TypeError(f"cannot write {type(value).__name__} to JSON")


def _intrinsic_dicts(cameras: Cameras, distorted: bool) -> list[dict]:
    K, out = cameras.K, []
    for i in range(len(cameras)):
        d = {"fl_x": float(K[i, 0, 0]), "fl_y": float(K[i, 1, 1]), "cx": float(K[i, 0, 2]),
             "cy": float(K[i, 1, 2]), "w": int(cameras.sizes[i, 0]), "h": int(cameras.sizes[i, 1])}
        if distorted:
            d.update(zip(("k1", "k2", "p1", "p2"), map(float, cameras.dist[i]), strict=True))
        out.append(d)
    return out


def default_ply_name(path: Path) -> str:
    return "sparse_pc.ply" if path.name == "transforms.json" else f"{path.stem}_sparse_pc.ply"


def write_transforms(
    scene: Scene, path: str | os.PathLike, ply_path: str | os.PathLike | None = None,
    extra: dict | None = None, overwrite: bool = False,
) -> Path:
    """Write a Scene (internal world-to-camera OpenCV) as nerfstudio transforms.json (c2w OpenGL), atomically.

    Global intrinsics when all cameras share them, per-frame otherwise; ``camera_model`` OPENCV when any
    camera has distortion (or an OPENCV model), else PINHOLE. Paths are relative to the json's folder. With
    points, also writes a PLY (``ply_path``, default ``sparse_pc.ply``, or ``<stem>_sparse_pc.ply`` for
    other json names, beside the json). Top-level keys:
    ``scene.extra["transforms"]`` updated with ``extra`` (the camera keys always win).
    """
    path = Path(path)
    if path.is_dir():
        path = path / "transforms.json"
    cams = scene.cameras
    check_skew(cams.K, cams.sizes, f"{path}: transforms.json")
    check_writable(path, overwrite)
    base = path.parent
    has_points = scene.points is not None and len(scene.points) > 0
    if has_points:
        ply_path = Path(ply_path) if ply_path is not None else base / default_ply_name(path)
        check_writable(ply_path, overwrite)
    distorted = bool(np.any(cams.dist != 0) or "OPENCV" in cams.models)
    intr = _intrinsic_dicts(cams, distorted)
    shared = all(d == intr[0] for d in intr)
    meta: dict[str, Any] = {k: v for k, v in {**scene.extra.get("transforms", {}), **(extra or {})}.items()
                            if k not in CORE_KEYS}
    meta["camera_model"] = "OPENCV" if distorted else "PINHOLE"
    if shared:
        meta.update(intr[0])
    c2w = to_opengl_c2w(cams.R, cams.t)
    frames = []
    for i, image in enumerate(scene.images):
        frame: dict[str, Any] = {"file_path": relative_path(image, base), "transform_matrix": c2w[i].tolist()}
        if scene.masks is not None and scene.masks[i] is not None:
            frame["mask_path"] = relative_path(scene.masks[i], base)
        if not shared:
            frame.update(intr[i])
        frames.append(frame)
    meta["frames"] = frames
    if not has_points:
        atomic_write_text(path, json.dumps(meta, indent=2, default=json_default) + "\n", overwrite=overwrite)
        return path
    from rayinit.io import write_ply

    meta["ply_file_path"] = relative_path(ply_path, base)
    text = json.dumps(meta, indent=2, default=json_default)  # fail before writing anything
    # one transaction: the json is written first and moved into place after the PLY, so a failure of
    # either (a full disk) leaves neither behind
    with atomic_output(path, overwrite=overwrite) as tmp:
        tmp.write_bytes((text + "\n").encode("utf-8"))
        write_ply(ply_path, scene.points, scene.colors, overwrite=overwrite)
    return path
