"""LLFF ``poses_bounds.npy``: one row per image of ``images/`` (or ``images_4`` ...) in sorted-name order."""

from __future__ import annotations

import io
import os
import re
from pathlib import Path

import numpy as np
from PIL import Image

from rayinit.conventions import from_llff, to_llff
from rayinit.io.atomic import atomic_write_bytes, check_writable
from rayinit.scene import Cameras, Scene

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg"}


def list_images(folder: Path) -> list[Path]:
    """Image files of ``folder`` (png/jpg/jpeg, any case, not hidden), sorted by name."""
    return sorted(p for p in folder.iterdir()
                  if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES and not p.name.startswith("."))


def _images_folder(folder: Path, images_subdir: str | None) -> Path:
    if images_subdir is not None:
        return folder / images_subdir
    if (folder / "images").is_dir():
        return folder / "images"
    scaled = sorted((int(m.group(1)), p) for p in folder.iterdir()
                    if p.is_dir() and (m := re.fullmatch(r"images_(\d+)", p.name)))
    if not scaled:
        raise FileNotFoundError(f"{folder}: no images/ or images_N/ folder")
    return scaled[0][1]


def _masks(folder: Path, images: list[Path]) -> list[Path | None] | None:
    """Masks from ``folder/masks`` matched by stem (``a.png`` or ``a.jpg.png`` for image ``a.jpg``)."""
    mask_dir = folder / "masks"
    if not mask_dir.is_dir():
        return None
    by_stem: dict[str, Path] = {}
    for p in list_images(mask_dir):
        by_stem.setdefault(p.stem, p)
    masks = [by_stem.get(im.stem, by_stem.get(im.name)) for im in images]
    return masks if any(m is not None for m in masks) else None


def _row_problem(row: np.ndarray) -> str | None:
    """What is wrong with one poses_bounds row (None if nothing): finite numbers, a rotation, positive
    image size and focal length, 0 <= near <= far."""
    if not np.isfinite(row).all():
        return "contains NaN or Inf"
    mat = row[:15].reshape(3, 5)
    rot = mat[:, :3]
    if (np.abs(rot).max() > 1 + 1e-3 or not np.allclose(rot.T @ rot, np.eye(3), atol=1e-3)
            or abs(np.linalg.det(rot) - 1) > 1e-2):
        return "the 3 x 3 pose block is not a rotation"
    h, w, f = mat[:, 4]
    if h <= 0 or w <= 0 or f <= 0:
        return f"image size and focal length must be positive, got H={h:g}, W={w:g}, focal={f:g}"
    near, far = row[15:17]
    if not 0 <= near <= far:
        return f"bounds must satisfy 0 <= near <= far, got near={near:g}, far={far:g}"
    return None


def read_llff(folder: str | os.PathLike, images_subdir: str | None = None) -> Scene:
    """Read ``folder/poses_bounds.npy`` with its images -> Scene (internal world-to-camera OpenCV).

    The focal length is scaled to the actual image size (downscaled folders); bounds (N, 2) go to
    ``scene.extra["bounds"]``.
    """
    folder = Path(folder)
    path = folder / "poses_bounds.npy"
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found")
    try:
        poses_bounds = np.load(path, allow_pickle=False)
    except (ValueError, OSError) as err:
        raise ValueError(f"{path}: not a readable .npy file ({err})") from None
    if poses_bounds.ndim != 2 or poses_bounds.shape[1] != 17 or poses_bounds.dtype.kind not in "fiu":
        raise ValueError(f"{path}: expected an (N, 17) array of numbers, one row per image, got shape "
                         f"{poses_bounds.shape} of {poses_bounds.dtype}")
    image_dir = _images_folder(folder, images_subdir)
    if not image_dir.is_dir():
        raise FileNotFoundError(f"{image_dir}: image folder not found")
    images = list_images(image_dir)
    if len(images) != len(poses_bounds):
        raise ValueError(f"{path}: {len(poses_bounds)} poses but {len(images)} images in {image_dir}")
    for i, image in enumerate(images):
        problem = _row_problem(poses_bounds[i].astype(np.float64))
        if problem:
            raise ValueError(f"{path}: row {i} ({image.name}): {problem}")
    sizes = []
    for image in images:
        with Image.open(image) as img:
            sizes.append(img.size)
    try:
        R, t, K, wh, bounds = from_llff(poses_bounds, np.asarray(sizes, dtype=np.float64))
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from None
    cameras = Cameras(R, t, K, wh.round().astype(np.int64))
    return Scene(cameras, images, _masks(folder, images), extra={"bounds": bounds})


def write_llff(
    scene: Scene, folder: str | os.PathLike, bounds: np.ndarray | None = None, overwrite: bool = False
) -> Path:
    """Write ``folder/poses_bounds.npy`` for a Scene (internal world-to-camera OpenCV), rows in sorted
    image-name order; ``bounds`` (N, 2) near/far in scene order (default ``scene.extra["bounds"]``).

    LLFF stores no principal point, one focal and no distortion: other cameras raise ValueError.
    The images themselves are not copied.
    """
    path = check_writable(Path(folder) / "poses_bounds.npy", overwrite)
    if bounds is None:
        bounds = scene.extra.get("bounds")
        if bounds is None:
            raise ValueError("write_llff needs bounds (near, far) per image")
    bounds = np.asarray(bounds, dtype=np.float64).reshape(len(scene), 2)
    cams = scene.cameras
    if np.any(cams.dist != 0) or np.any(cams.K[:, 0, 1] != 0):
        raise ValueError("LLFF cannot store lens distortion or skew")
    order = sorted(range(len(scene)), key=lambda i: scene.images[i].name)
    rows = to_llff(cams.R[order], cams.t[order], cams.K[order], cams.sizes[order], bounds[order])
    buffer = io.BytesIO()
    np.save(buffer, rows)
    Path(folder).mkdir(parents=True, exist_ok=True)
    return atomic_write_bytes(path, buffer.getvalue(), overwrite=overwrite)
