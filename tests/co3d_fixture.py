"""A tiny CO3D dataset in the real on-disk format, written from synthetic renders with exact cameras.

Per category: ``frame_annotations.jgz``, ``sequence_annotations.jgz``, set lists (v2:
``set_lists/set_lists_fewview_dev.json``; v1: ``set_lists.json``), ``<seq>/images/frameNNNNNN.jpg`` and
``<seq>/masks/frameNNNNNN.png``. Sequence 0 is in "train", sequence 1 in "test", and one more
low-quality sequence (score 0.3) in "train" that a loader must drop. Images are cut from square renders
to landscape (first category) or portrait (others) so the NDC formats differ; frame 0 of each train
sequence has an empty mask. A marker (white dot on a black disc) is painted at the projection of one
known 3D point (nearest to all optical axes) in every frame.

PyTorch3D NDC cameras are written here from first principles, independent of ``rayinit.conventions``:
R_p3d = (F R)^T, T_p3d = F t with F = diag(-1, -1, 1); f_ndc = f_px / r, p_ndc = (half - c_px) / r,
half = (W/2, H/2), r = min(half) ("ndc_isotropic", v2) or r = half per axis ("ndc_norm_image_bounds", v1).
"""

from __future__ import annotations

import gzip
import json
from pathlib import Path

import numpy as np
from PIL import Image

from rayinit.data.synthetic import synthesize
from rayinit.scene import Cameras

F = np.diag([-1.0, -1.0, 1.0])
MARKER_RADIUS = 4.0  # black disc radius, pixels
MARKER_SIGMA = 1.0  # white Gaussian dot inside it, pixels


def axes_point(cameras: Cameras) -> np.ndarray:
    """World point nearest (least squares) to all optical axes of world-to-camera OpenCV ``cameras``."""
    a = cameras.R[:, 2, :]
    P = np.eye(3)[None] - a[:, :, None] * a[:, None, :]
    return np.linalg.solve(P.sum(0), np.einsum("nij,nj->i", P, cameras.centers))


def project(cameras: Cameras, X: np.ndarray) -> np.ndarray:
    """World point X (3,) -> pixel coordinates (N, 2) under world-to-camera OpenCV ``cameras``."""
    x = np.einsum("nij,nj->ni", cameras.K, np.einsum("nij,j->ni", cameras.R, X) + cameras.t)
    return x[:, :2] / x[:, 2:]


def paint_marker(image: np.ndarray, p: np.ndarray) -> None:
    """Paint the marker centred at continuous pixel p (top-left pixel centre at 0.5) in place."""
    h, w = image.shape[:2]
    yy, xx = np.mgrid[0:h, 0:w] + 0.5
    r2 = (xx - p[0]) ** 2 + (yy - p[1]) ** 2
    disc = r2 <= MARKER_RADIUS**2
    dot = 255.0 * np.exp(-r2 / (2 * MARKER_SIGMA**2))
    image[disc] = np.round(dot[disc])[:, None].astype(np.uint8)


def to_pytorch3d_ndc(cameras: Cameras, isotropic: bool) -> list[dict]:
    """Viewpoint annotations of world-to-camera OpenCV ``cameras`` (first principles, see module doc)."""
    out = []
    for R, t, K, (w, h) in zip(cameras.R, cameras.t, cameras.K, cameras.sizes, strict=True):
        half = np.array([w, h], np.float64) / 2.0
        r = np.full(2, half.min()) if isotropic else half
        f_px, c_px = np.array([K[0, 0], K[1, 1]]), np.array([K[0, 2], K[1, 2]])
        out.append({
            "R": (F @ R).T.tolist(), "T": (F @ t).tolist(),
            "focal_length": (f_px / r).tolist(), "principal_point": ((half - c_px) / r).tolist(),
            "intrinsics_format": "ndc_isotropic" if isotropic else "ndc_norm_image_bounds",
        })
    return out


def _cut(views, landscape: bool, size: int) -> tuple[np.ndarray, np.ndarray, Cameras]:
    """Cut square renders to 3:4 / 4:3 images; K's principal point moves with the cut."""
    short = size * 3 // 4
    off = (size - short) // 2
    K = views.cameras.K.copy()
    if landscape:
        images, masks = views.images[:, off:off + short], views.masks[:, off:off + short]
        K[:, 1, 2] -= off
        sizes = np.tile([size, short], (len(K), 1))
    else:
        images, masks = views.images[:, :, off:off + short], views.masks[:, :, off:off + short]
        K[:, 0, 2] -= off
        sizes = np.tile([short, size], (len(K), 1))
    cams = Cameras(views.cameras.R, views.cameras.t, K, sizes)
    return np.ascontiguousarray(images), np.ascontiguousarray(masks), cams


def write_co3d_fixture(
    root: Path, categories: tuple[str, ...] = ("apple", "ball"), n_sequences: int = 2, n_frames: int = 6,
    size: int = 96, version: int = 2, seed: int = 0,
) -> dict[str, dict]:
    """Write the dataset under ``root``; returns per "<category>/<sequence>": ``cameras`` (exact, internal
    convention, one per frame in frame order), ``frame_numbers``, ``marker`` (3,), ``split``."""
    truth: dict[str, dict] = {}
    for c, category in enumerate(categories):
        cat_dir = root / category
        frames, seq_annos = [], []
        lists: dict[str, list] = {"train": [], "val": [], "test": []}
        for s in range(n_sequences + 1):
            name = f"{100 + 10 * c + s}_{1000 + s}_{2000 + c}"
            quality, split = (0.3, "train") if s == n_sequences else (0.9, "train" if s == 0 else "test")
            views = synthesize(seed + 100 * c + s, n_frames, size=size)
            images, masks, cams = _cut(views, c == 0, size)
            if s == 0:
                masks[0] = False
            marker = axes_point(cams)
            numbers = 3 * np.arange(n_frames) + 1
            (cat_dir / name / "images").mkdir(parents=True)
            (cat_dir / name / "masks").mkdir(parents=True)
            for i, (vp, p) in enumerate(zip(to_pytorch3d_ndc(cams, version == 2), project(cams, marker),
                                            strict=True)):
                img_path = f"{category}/{name}/images/frame{numbers[i]:06d}.jpg"
                mask_path = f"{category}/{name}/masks/frame{numbers[i]:06d}.png"
                image = images[i].copy()
                paint_marker(image, p)
                Image.fromarray(image).save(root / img_path, quality=98)
                Image.fromarray(masks[i].astype(np.uint8) * 255).save(root / mask_path)
                frames.append({
                    "sequence_name": name, "frame_number": int(numbers[i]), "frame_timestamp": float(i) / 30,
                    "image": {"path": img_path, "size": [int(image.shape[0]), int(image.shape[1])]},
                    "depth": None, "mask": {"path": mask_path, "mass": float(masks[i].sum())},
                    "viewpoint": vp, "meta": {},
                })
                lists[split].append([name, int(numbers[i]), img_path])
            seq_annos.append({"sequence_name": name, "category": category, "video": None,
                              "point_cloud": None, "viewpoint_quality_score": quality})
            truth[f"{category}/{name}"] = {"cameras": cams, "frame_numbers": numbers, "marker": marker,
                                           "split": split, "quality": quality}
        _write_jgz(cat_dir / "frame_annotations.jgz", frames)
        _write_jgz(cat_dir / "sequence_annotations.jgz", seq_annos)
        if version == 2:
            (cat_dir / "set_lists").mkdir()
            (cat_dir / "set_lists" / "set_lists_fewview_dev.json").write_text(json.dumps(lists))
        else:
            v1 = {"train_known": lists["train"], "train_unseen": [], "test_known": lists["test"],
                  "test_unseen": []}
            (cat_dir / "set_lists.json").write_text(json.dumps(v1))
    return truth


def _write_jgz(path: Path, data) -> None:
    with gzip.open(path, "wt", encoding="utf-8") as f:
        json.dump(data, f)
