"""CO3D (v2, and v1 annotations) in its own on-disk format, as N-view samples (see ``scene_dataset``).

Layout read, per category folder ``root/<category>/``: ``frame_annotations.jgz`` (gzipped JSON list of
frames: ``sequence_name``, ``frame_number``, ``image`` {``path``, ``size`` [H, W]}, ``mask`` {``path``},
``viewpoint`` {``R``, ``T``, ``focal_length``, ``principal_point``, ``intrinsics_format``}),
``sequence_annotations.jgz`` (``viewpoint_quality_score`` per sequence), set lists
``set_lists/set_lists_<subset>.json`` (v2: {"train": [[sequence, frame, path], ...], "val", "test"}) or
``set_lists.json`` (v1: "train_known", "train_unseen", "test_known", ...). Paths are relative to root.

Cameras are PyTorch3D NDC cameras (row-vector X_cam = X_world R + T, +X left, +Y up). Intrinsics, with
half = (W/2, H/2) and the rescale r of the format (as PyTorch3D implicitron's JSON index dataset):
``f_px = f r``, ``c_px = half - p r``, where r = min(W, H)/2 for "ndc_isotropic" (CO3Dv2) and
r = half per axis for "ndc_norm_image_bounds" (v1: both image axes span [-1, 1]). v1 values are first
rescaled to the isotropic form (f, p times half / min(half)), then ``conventions.from_pytorch3d``
gives rayinit's cameras. Object boxes come from the masks (> 0.4, as the reference preprocessing).
"""

from __future__ import annotations

import gzip
import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rayinit.conventions import from_pytorch3d
from rayinit.data.crops import CropConfig, bbox_from_mask
from rayinit.data.scene_dataset import (
    DEFAULT_CROP,
    MultiViewDataset,
    fit_cameras_to_images,
    load_mask,
    load_rgb,
    make_sample,
)
from rayinit.scene import Cameras

# The paper's split of the 51 CO3D categories. Source: jasonyzhang/RayDiffusion,
# ray_diffusion/dataset/co3d_v2.py (TRAINING_CATEGORIES, TEST_CATEGORIES), same as RelPose++.
SEEN_CATEGORIES = (
    "apple", "backpack", "banana", "baseballbat", "baseballglove", "bench", "bicycle", "bottle", "bowl",
    "broccoli", "cake", "car", "carrot", "cellphone", "chair", "cup", "donut", "hairdryer", "handbag",
    "hydrant", "keyboard", "laptop", "microwave", "motorcycle", "mouse", "orange", "parkingmeter", "pizza",
    "plant", "stopsign", "teddybear", "toaster", "toilet", "toybus", "toyplane", "toytrain", "toytruck",
    "tv", "umbrella", "vase", "wineglass",
)
UNSEEN_CATEGORIES = (
    "ball", "book", "couch", "frisbee", "hotdog", "kite", "remote", "sandwich", "skateboard", "suitcase",
)
INTRINSICS_FORMATS = ("ndc_isotropic", "ndc_norm_image_bounds")


def resolve_categories(categories: str | Sequence[str]) -> list[str]:
    """"seen" (41), "unseen" (10), "all" (51) or category names -> sorted category names."""
    names = [categories] if isinstance(categories, str) else list(categories)
    groups = {"seen": SEEN_CATEGORIES, "unseen": UNSEEN_CATEGORIES}
    groups["all"] = SEEN_CATEGORIES + UNSEEN_CATEGORIES
    return sorted({c for name in names for c in groups.get(name, (name,))})


def to_isotropic_ndc(
    focal: np.ndarray, principal: np.ndarray, image_sizes: np.ndarray, intrinsics_format: str
) -> tuple[np.ndarray, np.ndarray]:
    """PyTorch3D NDC focal (N, 2) and principal point (N, 2) of ``intrinsics_format`` -> "ndc_isotropic"
    values (what ``conventions.from_pytorch3d`` reads), for images of size (N, 2) (W, H)."""
    if intrinsics_format not in INTRINSICS_FORMATS:
        raise ValueError(f"unknown intrinsics_format {intrinsics_format!r}; known: {INTRINSICS_FORMATS}")
    focal = np.asarray(focal, np.float64).reshape(-1, 2)
    principal = np.asarray(principal, np.float64).reshape(-1, 2)
    if intrinsics_format == "ndc_isotropic":
        return focal, principal
    wh = np.asarray(image_sizes, np.float64).reshape(-1, 2)
    ratio = wh / wh.min(axis=1, keepdims=True)  # half / min(half), per axis
    return focal * ratio, principal * ratio


@dataclass
class Co3dSequence:
    """One sequence's frames in a split: paths relative to the root, cameras in rayinit's convention."""

    category: str
    name: str
    frame_numbers: np.ndarray
    images: list[str]
    masks: list[str | None]
    cameras: Cameras


def _read_jgz(path: Path):
    with gzip.open(path, "rt", encoding="utf-8") as f:
        return json.load(f)


def _split_keys(lists: dict, split: str) -> list[str]:
    if split in lists:
        return [split]
    keys = [k for k in lists if k.startswith(f"{split}_")]  # v1: train_known, train_unseen, ...
    if not keys:
        raise ValueError(f"split {split!r} not in the set lists (keys: {sorted(lists)})")
    return keys


def read_split(category_dir: Path, split: str | None, subset: str) -> set[tuple[str, int]] | None:
    """(sequence, frame_number) pairs of ``split`` from the category's set lists; None = every frame."""
    if split is None:
        return None
    v2, v1 = category_dir / "set_lists" / f"set_lists_{subset}.json", category_dir / "set_lists.json"
    path = v2 if v2.is_file() else v1
    if not path.is_file():
        raise FileNotFoundError(f"{category_dir}: no set list {v2.name} or {v1.name}")
    with open(path, encoding="utf-8") as f:
        lists = json.load(f)
    return {(str(e[0]), int(e[1])) for key in _split_keys(lists, split) for e in lists[key]}


def _good_pose(R: np.ndarray, T: np.ndarray) -> bool:
    """The reference implementation's filter: |T| < 1e5 and det R within 0.99..1.01."""
    det = np.linalg.det(R)
    return bool(np.isfinite(T).all() and np.abs(T).max() < 1e5 and ((det > 0.99) & (det < 1.01)).all())


def read_category(
    root: Path, category: str, split: str | None = "train", subset: str = "fewview_dev",
    min_quality: float | None = 0.5,
) -> list[Co3dSequence]:
    """The sequences of one category in ``split`` (quality above ``min_quality``, valid poses)."""
    cat_dir = root / category
    frames = _read_jgz(cat_dir / "frame_annotations.jgz")
    quality: dict[str, float] = {}
    if (cat_dir / "sequence_annotations.jgz").is_file():
        for s in _read_jgz(cat_dir / "sequence_annotations.jgz"):
            if s.get("viewpoint_quality_score") is not None:
                quality[s["sequence_name"]] = float(s["viewpoint_quality_score"])
    keep = read_split(cat_dir, split, subset)
    by_seq: dict[str, list[dict]] = {}
    for fr in frames:
        key = (str(fr["sequence_name"]), int(fr["frame_number"]))
        if keep is None or key in keep:
            by_seq.setdefault(key[0], []).append(fr)
    sequences = []
    for name in sorted(by_seq):
        if min_quality is not None and name in quality and quality[name] <= min_quality:
            continue
        seq = _sequence(category, name, sorted(by_seq[name], key=lambda fr: int(fr["frame_number"])))
        if seq is not None:
            sequences.append(seq)
    return sequences


def _sequence(category: str, name: str, frames: list[dict]) -> Co3dSequence | None:
    vp = [fr["viewpoint"] for fr in frames]
    R = np.array([v["R"] for v in vp], np.float64).reshape(-1, 3, 3)
    T = np.array([v["T"] for v in vp], np.float64).reshape(-1, 3)
    if not _good_pose(R, T):
        return None
    sizes = np.array([fr["image"]["size"][::-1] for fr in frames], np.int64)  # [H, W] -> (W, H)
    focal = np.array([np.broadcast_to(v["focal_length"], 2) for v in vp], np.float64)
    principal = np.array([v["principal_point"] for v in vp], np.float64)
    for fmt in {v.get("intrinsics_format", "ndc_norm_image_bounds") for v in vp}:
        rows = [i for i, v in enumerate(vp) if v.get("intrinsics_format", "ndc_norm_image_bounds") == fmt]
        focal[rows], principal[rows] = to_isotropic_ndc(focal[rows], principal[rows], sizes[rows], fmt)
    R_cv, t_cv, K = from_pytorch3d(R, T, focal, principal, sizes)
    masks = [(fr.get("mask") or {}).get("path") for fr in frames]
    return Co3dSequence(category, name, np.array([int(fr["frame_number"]) for fr in frames]),
                        [fr["image"]["path"] for fr in frames], masks, Cameras(R_cv, t_cv, K, sizes))


class CO3DDataset(MultiViewDataset):
    """CO3D sequences as random N-view samples; index i is sequence i % S, draw i // S.

    ``categories``: "seen" / "unseen" / "all" or names; ``split`` "train" / "val" / "test" of the
    ``subset`` set lists ("fewview_dev" as the reference code; None: every frame). Sequences with a
    viewpoint quality score <= ``min_quality`` or invalid poses are dropped (as the reference). Views
    whose mask is empty are skipped for other frames while there are any (else the centre square).
    """

    def __init__(
        self, root: str | os.PathLike, categories: str | Sequence[str] = "seen", split: str | None = "train",
        subset: str = "fewview_dev", n_views: int | tuple[int, int] = (2, 8), repeats: int = 1, seed: int = 0,
        augment: bool | None = None, crop: CropConfig = DEFAULT_CROP, grid: int = 16,
        min_quality: float | None = 0.5,
    ) -> None:
        augment = split == "train" if augment is None else augment
        super().__init__(n_views, seed, augment, crop, grid)
        self.root, self.repeats = Path(root), repeats
        self.categories = resolve_categories(categories)
        self.sequences: list[Co3dSequence] = []
        for category in self.categories:
            for seq in read_category(self.root, category, split, subset, min_quality):
                if len(seq.images) >= self.n_views[0]:
                    self.sequences.append(seq)
        if not self.sequences:
            raise ValueError(f"{self.root}: no CO3D sequence of {categories} in split {split!r}")
        self._boxes: dict[int, np.ndarray] = {}

    def __len__(self) -> int:
        return len(self.sequences) * self.repeats

    def available(self, index: int) -> int:
        return len(self.sequences[index % len(self.sequences)].images)

    def box(self, k: int, i: int) -> np.ndarray | None:
        """Mask bounding box of frame i of sequence k, None if no mask or an empty one (cached per
        worker in a float32 table per sequence: 16 bytes a frame; NaN unknown, inf none)."""
        table = self._boxes.get(k)
        if table is None:
            table = self._boxes[k] = np.full((len(self.sequences[k].images), 4), np.nan, np.float32)
        if np.isnan(table[i, 0]):
            path = self.sequences[k].masks[i]
            full = None if path is None else self.root / path
            mask = load_mask(full) if full is not None and full.is_file() else None
            box = None if mask is None else bbox_from_mask(mask, self.crop.mask_threshold)
            table[i] = np.inf if box is None else box
        return None if np.isinf(table[i, 0]) else table[i].astype(np.float64)

    def __getitem__(self, index: int) -> dict:
        if not 0 <= index < len(self):
            raise IndexError(index)
        k = index % len(self.sequences)
        seq, rng, n = self.sequences[k], self.rng(index), self.num_views(index)
        order = rng.permutation(len(seq.images)).tolist()
        ids = [i for i in order if self.box(k, i) is not None][:n]
        ids += [i for i in order if i not in ids][: n - len(ids)]
        images = [load_rgb(self.root / seq.images[i]) for i in ids]
        cams = seq.cameras.subset(ids)
        fitted = fit_cameras_to_images(cams, [im.shape[1::-1] for im in images])
        scale = np.tile(fitted.sizes / cams.sizes, 2)  # boxes follow resized image files
        boxes = [None if self.box(k, i) is None else self.box(k, i) * scale[j] for j, i in enumerate(ids)]
        sample = make_sample(images, fitted, f"{seq.category}/{seq.name}", bboxes=boxes, crop=self.crop,
                             grid=self.grid, rng=rng if self.augment else None, view_ids=ids)
        sample["category"] = seq.category
        return sample
