"""``cameras.json`` scenes (shared/data/train_real): ``{"convention": "opencv_w2c", "frames": [{"file",
"width", "height", "K", "R", "t", optional "mask"}]}``, world-to-camera OpenCV, paths relative to the file.

Pixel convention (an assumption): the file's K follows "the OpenCV pixel-centre convention", read here as
the centre of the top-left pixel at (0, 0) (as cv2 keypoints). rayinit puts it at (0.5, 0.5), so reading
adds 0.5 to cx, cy and writing subtracts it.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from rayinit.conventions import nearest_rotation
from rayinit.io.atomic import atomic_write_text, check_writable
from rayinit.io.nerfstudio import relative_path
from rayinit.jsonfile import has_bool, read_json
from rayinit.scene import Cameras, Scene

CONVENTION = "opencv_w2c"
PIXEL_CENTER_SHIFT = 0.5  # internal cx, cy = file cx, cy + 0.5


def _array(frame: dict, key: str, shape: tuple[int, ...], what: str) -> np.ndarray:
    if key not in frame:
        raise ValueError(f"{what}: missing {key!r}")
    try:
        if has_bool(frame[key]):
            raise TypeError
        a = np.asarray(frame[key], dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{what}: {key!r} is not numeric") from None
    if a.shape != shape:
        raise ValueError(f"{what}: {key!r} must have shape {shape}, got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{what}: {key!r} contains NaN or Inf")
    return a


def _size(frame: dict, key: str, what: str) -> int:
    value = frame.get(key)
    number = isinstance(value, int | float) and not isinstance(value, bool)
    if not number or not math.isfinite(value) or value <= 0 or value != int(value):
        raise ValueError(f"{what}: {key!r} must be a positive integer, got {value!r}")
    return int(value)


def read_cameras_json(path: str | os.PathLike) -> Scene:
    """Read a cameras.json (file, or folder holding one) -> Scene (internal convention; cx, cy + 0.5)."""
    path = Path(path)
    if path.is_dir():
        path = path / "cameras.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: cameras.json not found")
    meta = read_json(path)
    if not isinstance(meta, dict) or meta.get("convention") != CONVENTION:
        raise ValueError(f"{path}: expected an object with \"convention\": \"{CONVENTION}\"")
    frames = meta.get("frames")
    if not isinstance(frames, list) or not frames:
        raise ValueError(f"{path}: missing or empty 'frames' list")
    R, t, K, sizes, images, masks = [], [], [], [], [], []
    for i, frame in enumerate(frames):
        if not isinstance(frame, dict) or not isinstance(frame.get("file"), str):
            raise ValueError(f"{path}: frame {i}: missing 'file'")
        what = f"{path}: frame {i} ({frame['file']})"
        rot = _array(frame, "R", (3, 3), what)
        if not np.allclose(rot @ rot.T, np.eye(3), atol=1e-4) or np.linalg.det(rot) < 0:
            raise ValueError(f"{what}: 'R' is not a rotation")
        R.append(nearest_rotation(rot)[0])
        t.append(_array(frame, "t", (3,), what))
        k = _array(frame, "K", (3, 3), what).copy()
        k[:2, 2] += PIXEL_CENTER_SHIFT
        K.append(k)
        sizes.append([_size(frame, "width", what), _size(frame, "height", what)])
        images.append(path.parent / frame["file"])
        masks.append(path.parent / frame["mask"] if frame.get("mask") else None)
    cameras = Cameras(np.asarray(R), np.asarray(t), np.asarray(K), np.asarray(sizes))
    extra = {"cameras_json": {k: v for k, v in meta.items() if k not in ("convention", "frames")}}
    return Scene(cameras, images, masks if any(m is not None for m in masks) else None, extra=extra)


def write_cameras_json(scene: Scene, path: str | os.PathLike, overwrite: bool = False) -> Path:
    """Write a Scene (internal world-to-camera OpenCV) as cameras.json (cx, cy - 0.5), atomically.

    Distortion cannot be stored: distorted cameras raise ValueError.
    """
    path = Path(path)
    if path.is_dir():
        path = path / "cameras.json"
    check_writable(path, overwrite)
    cams = scene.cameras
    if np.any(cams.dist != 0):
        raise ValueError(f"{path}: cameras.json stores undistorted cameras only")
    meta: dict[str, Any] = {"convention": CONVENTION, **scene.extra.get("cameras_json", {})}
    frames = []
    for i, image in enumerate(scene.images):
        k = cams.K[i].copy()
        k[:2, 2] -= PIXEL_CENTER_SHIFT
        frame: dict[str, Any] = {"file": relative_path(image, path.parent), "width": int(cams.sizes[i, 0]),
                                 "height": int(cams.sizes[i, 1]), "K": k.tolist(), "R": cams.R[i].tolist(),
                                 "t": cams.t[i].tolist()}
        if scene.masks is not None and scene.masks[i] is not None:
            frame["mask"] = relative_path(scene.masks[i], path.parent)
        frames.append(frame)
    meta["frames"] = frames
    return atomic_write_text(path, json.dumps(meta, indent=1) + "\n", overwrite=overwrite)
