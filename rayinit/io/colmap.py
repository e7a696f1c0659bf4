"""COLMAP models via pycolmap: world-to-camera, OpenCV axes, pixel centre (0.5, 0.5), as rayinit's convention.

Image names are paths relative to an image root folder, posix. Points are written without tracks.
"""

from __future__ import annotations

import errno
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pycolmap

from rayinit.conventions import intrinsics_matrix
from rayinit.io.atomic import DiskFull, atomic_output, check_writable, free_bytes
from rayinit.io.colmapbin import check_binary_model
from rayinit.io.nerfstudio import check_skew
from rayinit.scene import CAMERA_MODELS, MAX_SIDE, Cameras, Scene

READABLE_MODELS = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV")  # smallest first
_FREE_DIST = {"SIMPLE_PINHOLE": 0, "PINHOLE": 0, "SIMPLE_RADIAL": 1, "RADIAL": 2, "OPENCV": 4}
_ONE_FOCAL = ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL")


def _holds(model: str, K: np.ndarray, dist: np.ndarray) -> bool:
    """Whether COLMAP ``model`` holds K (pixels) and OpenCV k1 k2 p1 p2 exactly."""
    return not np.any(dist[_FREE_DIST[model]:] != 0) and (model not in _ONE_FOCAL or K[0, 0] == K[1, 1])


def colmap_camera(K: np.ndarray, dist: np.ndarray, size: tuple[int, int], camera_id: int,
                  model: str = "PINHOLE") -> pycolmap.Camera:
    """A pycolmap Camera (``size`` (W, H)) holding K (pixels, pixel centre (0.5, 0.5)) and OpenCV k1 k2 p1 p2
    exactly: ``model`` where it can, else the smallest of READABLE_MODELS that can."""
    if model not in READABLE_MODELS:
        raise ValueError(f"camera model {model} is not one of {', '.join(READABLE_MODELS)}")
    d = np.asarray(dist, dtype=np.float64)
    if not _holds(model, K, d):
        model = next(m for m in READABLE_MODELS if _holds(m, K, d))
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    pinhole = [fx, cx, cy] if model in _ONE_FOCAL else [fx, fy, cx, cy]
    params = [*pinhole, *d[:_FREE_DIST[model]]]
    return pycolmap.Camera(model=model, width=int(size[0]), height=int(size[1]),
                           params=[float(p) for p in params], camera_id=int(camera_id))


def camera_intrinsics(camera: pycolmap.Camera, what: str = "COLMAP model"
                      ) -> tuple[np.ndarray, np.ndarray, str]:
    """K (3, 3) in pixels, OpenCV k1 k2 p1 p2 (4,) and the rayinit model (``scene.CAMERA_MODELS``: the radial
    ones are OPENCV) of a pycolmap camera of READABLE_MODELS; ValueError naming ``what`` for another model."""
    model, p = camera.model.name, [float(v) for v in camera.params]
    if model not in READABLE_MODELS:
        raise ValueError(f"{what}: camera {camera.camera_id} has model {model}; "
                         f"supported: {', '.join(READABLE_MODELS)}")
    fx, fy, cx, cy, *d = [p[0], *p] if model in _ONE_FOCAL else p
    dist = np.zeros(4)
    dist[:len(d)] = d
    return intrinsics_matrix(fx, fy, cx, cy)[0], dist, model if model in CAMERA_MODELS else "OPENCV"


def posed_cameras(rec: pycolmap.Reconstruction, what: str = "COLMAP model") -> tuple[list[str], Cameras]:
    """The posed images of a pycolmap model, sorted by name: their names and cameras (world-to-camera OpenCV,
    K in the model's pixels, distortion, rayinit model, size); ValueError naming ``what`` for an unreadable
    camera model or an image size below 1 or from ``scene.MAX_SIDE`` up (named by camera id and image here,
    where Cameras could only give its index)."""
    posed = sorted((im for im in rec.images.values() if im.has_pose), key=lambda im: im.name)
    poses = np.array([im.cam_from_world().matrix() for im in posed]).reshape(-1, 3, 4)
    K, dist, models, sizes = np.zeros((len(posed), 3, 3)), np.zeros((len(posed), 4)), [], []
    for k, im in enumerate(posed):
        camera = rec.cameras[im.camera_id]
        K[k], dist[k], model = camera_intrinsics(camera, what)
        w, h = camera.width, camera.height
        if not (0 < w < MAX_SIDE and 0 < h < MAX_SIDE):
            raise ValueError(f"{what}: camera {im.camera_id} (image {im.name}) has size {w} x {h} pixels; "
                             f"each side must be 1 to {MAX_SIDE - 1}")
        models.append(model)
        sizes.append([w, h])
    return [im.name for im in posed], Cameras(poses[:, :, :3], poses[:, :, 3], K, sizes, dist, models)


def cameras_to_reconstruction(
    names: Sequence[str], cameras: Cameras, keypoints: Sequence[np.ndarray] | None = None,
    model: str | None = None, shared: bool = False,
) -> pycolmap.Reconstruction:
    """A pycolmap model of ``cameras`` (world-to-camera OpenCV, K in pixels), no points: image i named
    ``names[i]``, id i + 1, with ``keypoints[i]`` (M, 2) in pixels (none without). Cameras by
    ``colmap_camera`` (``model``, else ``cameras.models[i]``, kept where exact): one per image (id i + 1),
    or with ``shared`` one per distinct (model, size, params), ids in order of first use."""
    rec = pycolmap.Reconstruction()
    camera_ids: dict[object, int] = {}
    for i, name in enumerate(names):
        camera = colmap_camera(cameras.K[i], cameras.dist[i], cameras.sizes[i], 0,
                               model or cameras.models[i])
        key = (camera.model.name, camera.width, camera.height, tuple(camera.params)) if shared else i
        if key not in camera_ids:
            camera.camera_id = camera_ids[key] = len(camera_ids) + 1
            rec.add_camera_with_trivial_rig(camera)
        xy = np.zeros((0, 2)) if keypoints is None else keypoints[i]
        image = pycolmap.Image(name=name, keypoints=xy, camera_id=camera_ids[key], image_id=i + 1)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(cameras.R[i]),
                                                                 cameras.t[i]))
    return rec


def image_names(scene: Scene, image_root: str | os.PathLike) -> list[str]:
    """Image paths relative to ``image_root`` (posix); ValueError for images outside it or duplicates."""
    root = Path(image_root).absolute()
    names = []
    for image in scene.images:
        rel = Path(os.path.relpath(Path(image).absolute(), root))
        if rel.parts and rel.parts[0] == "..":
            raise ValueError(f"image {image} is not inside the image root {root}; pass --image-root")
        names.append(rel.as_posix())
    if len(set(names)) != len(names):
        raise ValueError(f"duplicate image names relative to {root}")
    return names


def check_text_names(names) -> None:
    """ValueError for image names with whitespace: COLMAP's text format splits lines at it (the binary
    format keeps any name)."""
    spaced = [name for name in names if any(ch.isspace() for ch in name)]
    if spaced:
        raise ValueError(f"a COLMAP text model cannot hold file names with spaces ({len(spaced)}, e.g. "
                         f"{spaced[0]!r}): rename the files or write the binary model (no --text)")


def default_image_root(scene: Scene) -> Path:
    """The deepest folder holding all of the scene's images."""
    return Path(os.path.commonpath([str(Path(p).absolute().parent) for p in scene.images]))


def scene_to_reconstruction(scene: Scene, image_root: str | os.PathLike) -> pycolmap.Reconstruction:
    """Scene (internal world-to-camera OpenCV) -> pycolmap.Reconstruction in the same convention.

    One camera per distinct (model, size, params); image ids 1..N in scene order; points3D with colours
    (black without) and empty tracks.
    """
    cams = scene.cameras
    check_skew(cams.K, cams.sizes, "a COLMAP model")
    rec = cameras_to_reconstruction(image_names(scene, image_root), cams, shared=True)
    if scene.points is not None:
        colors = np.zeros((len(scene.points), 3), np.uint8) if scene.colors is None else scene.colors
        for xyz, rgb in zip(np.asarray(scene.points, np.float64), np.asarray(colors, np.uint8), strict=True):
            rec.add_point3D(xyz, pycolmap.Track(), rgb)
    return rec


def reconstruction_to_scene(
    rec: pycolmap.Reconstruction, image_root: str | os.PathLike, what: str = "COLMAP model"
) -> Scene:
    """pycolmap.Reconstruction (world-to-camera OpenCV) -> Scene, images sorted by name, posed ones only,
    points in id order.

    Names of images without a pose go to ``scene.extra["unregistered"]``.
    """
    root = Path(image_root)
    names, cameras = posed_cameras(rec, what)
    if not names:
        raise ValueError(f"{what}: no registered images")
    points = colors = None
    if rec.num_points3D():
        pts = [rec.points3D[i] for i in sorted(rec.point3D_ids())]  # id order: the order written
        points = np.array([p.xyz for p in pts], dtype=np.float64)
        colors = np.array([p.color for p in pts], dtype=np.uint8)
    unregistered = sorted(im.name for im in rec.images.values() if not im.has_pose)
    extra = {"unregistered": unregistered} if unregistered else {}
    return Scene(cameras, [root / name for name in names], None, points, colors, extra)


def _has_model(folder: Path) -> bool:
    return any((folder / f"cameras.{ext}").is_file() for ext in ("bin", "txt"))


def find_model(path: str | os.PathLike) -> tuple[Path, Path]:
    """(model folder, workspace folder) for a COLMAP model folder or a workspace holding sparse/0."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist")
    for model in (path, path / "sparse" / "0", path / "sparse"):
        if _has_model(model):
            break
    else:
        raise ValueError(f"{path}: no COLMAP model (looked for cameras.bin|txt in ., sparse/0, sparse)")
    if model != path:
        return model, path
    if model.parent.name == "sparse":
        return model, model.parent.parent
    return model, (model.parent if model.name == "sparse" else model.parent)


def read_colmap(model_dir: str | os.PathLike, image_root: str | os.PathLike | None = None) -> Scene:
    """Read a COLMAP model (binary or text; model folder or a workspace with sparse/0) -> Scene.

    World-to-camera OpenCV in both. ``image_root`` defaults to ``<workspace>/images`` if it exists,
    else the model folder's parent.
    """
    model, workspace = find_model(model_dir)
    if image_root is None:
        image_root = workspace / "images" if (workspace / "images").is_dir() else model.parent
    if (model / "cameras.bin").is_file():
        check_binary_model(model)
    try:
        rec = pycolmap.Reconstruction(str(model))
    except Exception as err:  # pycolmap raises ValueError / RuntimeError with its own message
        raise ValueError(f"{model}: pycolmap could not read the model ({err})") from None
    return reconstruction_to_scene(rec, image_root, what=str(model))


def _counts(rec: pycolmap.Reconstruction) -> tuple[int, int, int]:
    return rec.num_cameras(), rec.num_reg_images(), rec.num_points3D()


def write_checked(rec: pycolmap.Reconstruction, folder: str | os.PathLike, text: bool = False) -> None:
    """Write ``rec`` into the existing ``folder`` (binary, or text) and read it back: pycolmap does not
    check its writes, so a full disk leaves truncated files behind an exit without error. Raises
    ``DiskFull`` where what was read back differs and the disk has (next to) nothing left, else OSError."""
    folder = Path(folder)
    (rec.write_text if text else rec.write_binary)(str(folder))
    problem = None
    try:
        if not text:
            check_binary_model(folder)
        back = pycolmap.Reconstruction()
        (back.read_text if text else back.read_binary)(str(folder))
        if _counts(back) != _counts(rec):
            problem = f"cameras, images, points {_counts(back)} read back of {_counts(rec)} written"
    except Exception as err:  # pycolmap raises ValueError / RuntimeError / IndexError on damaged files
        problem = str(err).splitlines()[0] if str(err) else type(err).__name__
    if problem is None:
        return
    if free_bytes(folder) < FULL_BELOW:
        raise DiskFull(folder, errno.ENOSPC, "; the COLMAP model read back was incomplete")
    raise OSError(errno.EIO, f"{folder}: the COLMAP model read back differs from the one written ({problem})")


FULL_BELOW = 1 << 20  # bytes: a write that came back incomplete with less than this left met a full disk


def write_colmap(
    scene: Scene, model_dir: str | os.PathLike, image_root: str | os.PathLike | None = None,
    text: bool = False, overwrite: bool = False,
) -> Path:
    """Write a Scene (internal world-to-camera OpenCV) as a COLMAP model folder (binary, or text), atomically.

    ``image_root`` (default ``default_image_root(scene)``) is the folder image names are relative to.
    """
    model_dir = check_writable(model_dir, overwrite)
    rec = scene_to_reconstruction(scene, default_image_root(scene) if image_root is None else image_root)
    if text:
        check_text_names(im.name for im in rec.images.values())
    with atomic_output(model_dir, overwrite=overwrite) as tmp:
        tmp.mkdir()
        write_checked(rec, tmp, text)
    return model_dir
