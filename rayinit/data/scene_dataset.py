"""Multi-view training samples (crops, normalised cameras, rays) and the dataset over scene folders.

Every dataset here returns one scene's N views as a dict of tensors (``make_sample``):

- ``images`` (N, 3, S, S) float32 in [-1, 1]; ``crop_boxes`` (N, 4) float32, the crop boxes used, in
  full-image pixels; ``image_sizes`` (N, 2) int64 as (W, H); ``ndc`` (N, g*g, 2) cell centres in
  PyTorch3D NDC of the uncropped image; ``rays`` (N, g*g, 6) of the normalised cameras;
- ``R``, ``t``, ``K`` (float32): world-to-camera OpenCV cameras in the normalised world (the paper's
  normalisation: origin nearest all optical axes, view 0 has R = I and |t| = 1), K in full-image pixels;
- ``valid`` (N,) bool (all True; False marks padding after ``pad_collate``); ``view_ids`` (N,) int64
  frame indices in the scene; ``norm_scale`` (), ``norm_rotation`` (3, 3), ``norm_translation`` (3,):
  the world similarity X_norm = scale (rotation X + translation) (``geometry.SceneSimilarity``);
- ``scene``: the scene id (str).

Draws are seeded by (seed, epoch, index) only: a sample never depends on the worker that makes it, so
any ``DataLoader`` (any ``num_workers``) is deterministic and never duplicates an index.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
import torch
from PIL import Image

from rayinit.data.augment import PhotoAugConfig, augment_photo, to_uint8
from rayinit.data.crops import CropConfig, choose_box, crop_image, normalize_image
from rayinit.geometry import cameras_to_rays, ndc_coordinates, normalize_scene
from rayinit.scene import Cameras, Scene

DEFAULT_CROP = CropConfig()
MASK_SUFFIXES = (".png", ".jpg", ".jpeg")


class MultiViewDataset(torch.utils.data.Dataset):
    """Base: seeded per-index draws, N in [n_min, n_max], crop settings, ray grid.

    ``augment`` jitters the crop boxes (training); without it crops are the fixed x``crop.scale``
    squares (evaluation). ``set_epoch`` changes every draw (call it before building each epoch's
    iterator; workers' copies do not see it with ``persistent_workers``).
    """

    def __init__(
        self, n_views: int | tuple[int, int] = (2, 8), seed: int = 0, augment: bool = False,
        crop: CropConfig = DEFAULT_CROP, grid: int = 16,
    ) -> None:
        lo, hi = (n_views, n_views) if isinstance(n_views, int) else n_views
        if not 1 <= lo <= hi:
            raise ValueError(f"n_views must satisfy 1 <= min <= max, got {n_views}")
        self.n_views, self.seed, self.augment = (lo, hi), seed, augment
        self.crop, self.grid, self.epoch = crop, grid, 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def rng(self, index: int, stream: int = 0) -> np.random.Generator:
        """The generator of ``index``'s draws (``stream`` separates independent uses)."""
        return np.random.default_rng(np.random.SeedSequence([self.seed, self.epoch, index, stream]))

    def available(self, index: int) -> int:
        """How many views sample ``index`` can draw from (no limit by default)."""
        return self.n_views[1]

    def num_views(self, index: int) -> int:
        """N of sample ``index``: uniform in [n_min, n_max], capped by ``available`` (cheap; no I/O)."""
        n = int(self.rng(index, 1).integers(self.n_views[0], self.n_views[1] + 1))
        return min(n, self.available(index))


def make_sample(
    images: Sequence[np.ndarray], cameras: Cameras, scene_id: str, *,
    bboxes: Sequence[np.ndarray | None] | None = None, masks: Sequence[np.ndarray | None] | None = None,
    crop: CropConfig = DEFAULT_CROP, grid: int = 16, rng: np.random.Generator | None = None,
    view_ids: Sequence[int] | None = None, photometric: PhotoAugConfig | None = None,
) -> dict:
    """N full images (H, W, 3) uint8 with world-to-camera OpenCV ``cameras`` -> one sample dict.

    Crop boxes come from ``bboxes`` (object boxes), else ``masks``, else the centre square; ``rng``
    jitters them. With ``rng`` and ``photometric`` the crops are also augmented (``augment.augment_photo``,
    from a generator drawn after the boxes, so the boxes do not change). Cameras are normalised
    (``geometry.normalize_scene``) before computing the rays.
    """
    n = len(images)
    if len(cameras) != n:
        raise ValueError(f"{n} images but {len(cameras)} cameras")
    for i, img in enumerate(images):
        if tuple(img.shape[1::-1]) != tuple(cameras.sizes[i]):
            raise ValueError(f"view {i}: image is {img.shape[1::-1]} (W, H), its camera {cameras.sizes[i]}")
    boxes = [choose_box(tuple(cameras.sizes[i]), None if bboxes is None else bboxes[i],
                        None if masks is None else masks[i], crop, rng) for i in range(n)]
    crops = [crop_image(img[..., :3], box, crop.size) for img, box in zip(images, boxes, strict=True)]
    if rng is not None and photometric is not None:
        photo_rng = np.random.default_rng(rng.integers(2**63))
        crops = [augment_photo(to_uint8(c), photo_rng, photometric) for c in crops]
    crops = [normalize_image(c) for c in crops]
    boxes_t = torch.as_tensor(np.stack(boxes), dtype=torch.float64)
    R, t = torch.as_tensor(cameras.R), torch.as_tensor(cameras.t)
    K = torch.as_tensor(cameras.K)
    R_n, t_n, sim = normalize_scene(R, t)
    rays = cameras_to_rays(R_n, t_n, K, boxes_t, grid)
    sizes = torch.as_tensor(cameras.sizes, dtype=torch.int64)
    f32 = torch.float32
    return {
        "images": torch.from_numpy(np.stack(crops)).permute(0, 3, 1, 2).contiguous(),
        "crop_boxes": boxes_t.to(f32),
        "image_sizes": sizes,
        "ndc": ndc_coordinates(boxes_t, sizes, grid).to(f32),
        "rays": rays.to(f32),
        "R": R_n.to(f32), "t": t_n.to(f32), "K": K.to(f32),
        "valid": torch.ones(n, dtype=torch.bool),
        "view_ids": torch.as_tensor(np.arange(n) if view_ids is None else view_ids, dtype=torch.int64),
        "norm_scale": sim.scale.to(f32), "norm_rotation": sim.rotation.to(f32),
        "norm_translation": sim.translation.to(f32),
        "scene": scene_id,
    }


def load_rgb(path: str | os.PathLike) -> np.ndarray:
    """An image file -> (H, W, 3) uint8 RGB."""
    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"))


def load_mask(path: str | os.PathLike, size: tuple[int, int] | None = None) -> np.ndarray:
    """A mask image -> (H, W) uint8 0..255 (first channel), resized (nearest) to ``size`` (W, H) if given."""
    with Image.open(path) as im:
        im = im.convert("L")
        if size is not None and im.size != tuple(size):
            im = im.resize(tuple(size), Image.NEAREST)
        return np.asarray(im)


def fit_cameras_to_images(cameras: Cameras, sizes: np.ndarray) -> Cameras:
    """Cameras whose K is rescaled to images of ``sizes`` (N, 2) (W, H) where those differ (e.g. a
    downscaled image folder); pixel coordinates scale linearly with the top-left pixel centre at 0.5."""
    sizes = np.asarray(sizes, dtype=np.int64).reshape(-1, 2)
    if np.array_equal(sizes, cameras.sizes):
        return cameras
    scale = sizes / cameras.sizes
    K = cameras.K.copy()
    K[:, 0, :] *= scale[:, :1]
    K[:, 1, :] *= scale[:, 1:]
    return Cameras(cameras.R, cameras.t, K, sizes, cameras.dist, cameras.models)


def undistort(image: np.ndarray, K: np.ndarray, dist: np.ndarray, nearest: bool = False) -> np.ndarray:
    """Remove OpenCV (k1, k2, p1, p2) distortion of ``image`` keeping the same pinhole ``K`` (internal
    pixels). OpenCV indexes the top-left pixel centre as (0, 0): its K is ours with cx, cy - 0.5."""
    if not np.any(dist):
        return image
    K_cv = K.copy()
    K_cv[:2, 2] -= 0.5
    h, w = image.shape[:2]
    maps = cv2.initUndistortRectifyMap(K_cv, np.asarray(dist, np.float64), None, K_cv, (w, h), cv2.CV_32FC1)
    interp = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
    return cv2.remap(image, maps[0], maps[1], interp, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def load_views(
    scene: Scene, ids: Sequence[int], use_masks: bool = True, undistort_images: bool = True
) -> tuple[list[np.ndarray], list[np.ndarray | None], Cameras]:
    """Images, masks (or None) and cameras (pinhole, K fitted to the files' sizes) of views ``ids``."""
    images = [load_rgb(scene.images[i]) for i in ids]
    cams = fit_cameras_to_images(scene.cameras.subset(list(ids)), [im.shape[1::-1] for im in images])
    masks: list[np.ndarray | None] = []
    for j, i in enumerate(ids):
        path = scene.masks[i] if use_masks and scene.masks is not None else None
        found = path is not None and Path(path).is_file()
        masks.append(load_mask(path, images[j].shape[1::-1]) if found else None)
    if undistort_images and np.any(cams.dist):
        for j in range(len(ids)):
            images[j] = undistort(images[j], cams.K[j], cams.dist[j])
            if masks[j] is not None:
                masks[j] = undistort(masks[j], cams.K[j], cams.dist[j], nearest=True)
        cams = Cameras(cams.R, cams.t, cams.K, cams.sizes)
    return images, masks, cams


def find_scenes(root: str | os.PathLike) -> list[Path]:
    """``root`` if rayinit can read cameras there, else its sub-folders that it can read (sorted)."""
    from rayinit.io import detect_kind

    root = Path(root)
    try:
        detect_kind(root)
        return [root]
    except (ValueError, FileNotFoundError):
        pass
    found = []
    for sub in sorted(p for p in root.iterdir() if p.is_dir()) if root.is_dir() else []:
        try:
            detect_kind(sub)
            found.append(sub)
        except ValueError:
            continue
    if not found:
        raise ValueError(f"{root}: no scene with cameras found there or in its sub-folders")
    return found


def masks_beside(folder: Path, scene: Scene) -> list[Path | None] | None:
    """``folder/masks/<image name or stem>.{png,jpg,jpeg}`` for each image where the reader gave none."""
    if scene.masks is not None and any(m is not None for m in scene.masks):
        return scene.masks
    if not (folder / "masks").is_dir():
        return scene.masks
    found: list[Path | None] = []
    for p in scene.images:
        names = [p.name] + [p.stem + ext for ext in MASK_SUFFIXES]
        found.append(next((folder / "masks" / n for n in names if (folder / "masks" / n).is_file()), None))
    return found if any(m is not None for m in found) else scene.masks


def optical_axes(R: np.ndarray) -> np.ndarray:
    """World-to-camera rotations (N, 3, 3) -> unit optical axes (camera z in world) (N, 3)."""
    axes = np.asarray(R, np.float64)[:, 2, :]
    return axes / np.linalg.norm(axes, axis=1, keepdims=True)


def wide_views(axes: np.ndarray, n: int, rng: np.random.Generator, top: int = 3) -> list[int]:
    """``n`` distinct view ids with wide baselines: a random first view, then repeatedly one of the
    ``top`` views whose optical axis has the largest smallest angle to the chosen ones (uniformly among
    them); returned in random order."""
    if not 1 <= n <= len(axes):
        raise ValueError(f"cannot choose {n} of {len(axes)} views")
    chosen = [int(rng.integers(len(axes)))]
    nearest = np.full(len(axes), np.inf)
    for _ in range(n - 1):
        nearest = np.minimum(nearest, np.arccos(np.clip(axes @ axes[chosen[-1]], -1.0, 1.0)))
        score = nearest.copy()
        score[chosen] = -np.inf
        best = np.argsort(-score, kind="stable")[: min(top, len(axes) - len(chosen))]
        chosen.append(int(best[rng.integers(len(best))]))
    return [chosen[i] for i in rng.permutation(n)]


class SceneFolderDataset(MultiViewDataset):
    """Random N-view subsets of scene folders rayinit reads (transforms.json, COLMAP, LLFF, cameras.json).

    ``roots``: scene folders, or folders of scene folders (e.g. shared/data/train_real, or the output
    of ``rayinit synth``: the fixed held-out synthetic test split). Index i is scene i % S, draw
    i // S (``repeats`` draws per scene). Boxes: ``bboxes.json`` in the scene folder, else masks (the
    reader's, or ``masks/<stem>.png``), else the centre square. Distorted images are undistorted.
    Views are uniform draws, or with probability ``wide_prob`` wide-baseline ones (``wide_views``).
    With ``augment``, crops jitter and, given ``photometric``, are photometrically augmented.
    """

    def __init__(
        self, roots: str | os.PathLike | Sequence[str | os.PathLike], n_views: int | tuple[int, int] = (2, 8),
        repeats: int = 1, seed: int = 0, augment: bool = False, crop: CropConfig = DEFAULT_CROP,
        grid: int = 16, use_masks: bool = True, wide_prob: float = 0.0,
        photometric: PhotoAugConfig | None = None,
    ) -> None:
        from rayinit.io import read_scene
        from rayinit.io.bboxes import read_bboxes

        super().__init__(n_views, seed, augment, crop, grid)
        if not 0.0 <= wide_prob <= 1.0:
            raise ValueError(f"wide_prob must lie in [0, 1], got {wide_prob}")
        roots = [roots] if isinstance(roots, str | os.PathLike) else list(roots)
        self.repeats, self.use_masks = repeats, use_masks
        self.wide_prob, self.photometric = wide_prob, photometric
        self.folders: list[Path] = []
        self.scenes: list[Scene] = []
        self.bboxes: list[list[np.ndarray | None] | None] = []
        self.axes: list[np.ndarray] = []
        for folder in (f for root in roots for f in find_scenes(root)):
            scene = read_scene(folder)
            if len(scene) < self.n_views[0]:
                warnings.warn(f"{folder}: {len(scene)} views < {self.n_views[0]}; skipped", stacklevel=2)
                continue
            scene.masks = masks_beside(folder, scene)
            self.folders.append(folder)
            self.scenes.append(scene)
            self.bboxes.append(read_bboxes(folder / "bboxes.json", scene.images, strict=False))
            self.axes.append(optical_axes(scene.cameras.R))
        if not self.scenes:
            raise ValueError(f"no usable scene in {roots}")

    def __len__(self) -> int:
        return len(self.scenes) * self.repeats

    def available(self, index: int) -> int:
        return len(self.scenes[index % len(self.scenes)])

    def choose_views(self, index: int, n: int, rng: np.random.Generator) -> list[int]:
        """The view ids of sample ``index`` with ``n`` views: wide-baseline with probability ``wide_prob``
        (its own stream), else uniform from ``rng``."""
        k = index % len(self.scenes)
        if self.wide_prob > 0:
            wide_rng = self.rng(index, 2)
            if wide_rng.random() < self.wide_prob:
                return wide_views(self.axes[k], n, wide_rng)
        return rng.choice(len(self.scenes[k]), n, replace=False).tolist()

    def __getitem__(self, index: int) -> dict:
        if not 0 <= index < len(self):
            raise IndexError(index)
        return self.sample(index, self.num_views(index))

    def sample(self, index: int, n: int) -> dict:
        """Sample ``index`` with exactly ``n`` views (ValueError if its scene has fewer)."""
        if not 0 <= index < len(self):
            raise IndexError(index)
        k = index % len(self.scenes)
        scene, rng = self.scenes[k], self.rng(index)
        if not 1 <= n <= len(scene):
            raise ValueError(f"{self.folders[k].name}: cannot draw {n} of its {len(scene)} views")
        ids = self.choose_views(index, n, rng)
        images, masks, cams = load_views(scene, ids, self.use_masks)
        boxes = None
        if self.bboxes[k] is not None:
            boxes = [_rescale_box(self.bboxes[k][i], scene.cameras.sizes[i], cams.sizes[j])
                     for j, i in enumerate(ids)]
        return make_sample(images, cams, self.folders[k].name, bboxes=boxes, masks=masks, crop=self.crop,
                           grid=self.grid, rng=rng if self.augment else None, view_ids=ids,
                           photometric=self.photometric)


def _rescale_box(box: np.ndarray | None, from_size: np.ndarray, to_size: np.ndarray) -> np.ndarray | None:
    if box is None:
        return None
    s = np.asarray(to_size, np.float64) / np.asarray(from_size, np.float64)
    return np.asarray(box, np.float64) * np.tile(s, 2)
