"""Square object crops for the ray models: box choice, jitter, exact resampling, [-1, 1] normalisation.

Coordinates are continuous full-image pixels with the top-left pixel's centre at (0.5, 0.5) (the
internal convention of ``rayinit.conventions``); a box is [x0, y0, x1, y1] in them, so pixel-edge
bounding boxes such as [col_min, row_min, col_max + 1, row_max + 1] need no shift. Crop pixel (r, c)
of an S x S crop of box b has its centre at the full-image point
(x0 + (c + 0.5)(x1 - x0)/S, y0 + (r + 0.5)(y1 - y0)/S): ``crop_image`` samples exactly there.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

MEAN = 0.5  # per channel, as the reference model: x_in = (x / 255 - MEAN) / STD in [-1, 1]
STD = 0.5


@dataclass(frozen=True)
class CropConfig:
    """Crop settings. ``scale``: side of the square box over the object box's longer side (evaluation);
    with jitter, the scale is drawn from ``jitter_scale`` and the centre shifted by up to
    ``jitter_shift`` of the tight square's side per axis (the reference code's 1.1-1.2 and 0.07)."""

    size: int = 224
    scale: float = 1.15
    jitter_scale: tuple[float, float] = (1.1, 1.2)
    jitter_shift: float = 0.07
    mask_threshold: float = 0.4


def bbox_from_mask(mask: np.ndarray, threshold: float = 0.4) -> np.ndarray | None:
    """Pixel-edge bounding box [c_min, r_min, c_max + 1, r_max + 1] of a mask (H, W), or None if empty.

    Bool masks are used as they are; integer masks are read as 0..255 and floats as 0..1, foreground
    where the value exceeds ``threshold`` (0.4 as the reference preprocessing)."""
    mask = np.asarray(mask)
    if mask.ndim == 3:
        mask = mask[..., 0]
    if mask.dtype != bool:
        values = mask.astype(np.float32)
        fg = values / 255.0 > threshold if np.issubdtype(mask.dtype, np.integer) else values > threshold
    else:
        fg = mask
    rows, cols = np.flatnonzero(fg.any(axis=1)), np.flatnonzero(fg.any(axis=0))
    if len(rows) == 0:
        return None
    return np.array([cols[0], rows[0], cols[-1] + 1, rows[-1] + 1], dtype=np.float64)


def square_box(bbox: np.ndarray, scale: float = 1.0) -> np.ndarray:
    """The square box with the centre of ``bbox`` and side ``scale`` times its longer side."""
    x0, y0, x1, y1 = np.asarray(bbox, dtype=np.float64)
    half = max(x1 - x0, y1 - y0) * scale / 2.0
    cx, cy = (x0 + x1) / 2.0, (y0 + y1) / 2.0
    return np.array([cx - half, cy - half, cx + half, cy + half])


def center_square(image_size: tuple[int, int]) -> np.ndarray:
    """The largest centred square box inside an image of size (W, H)."""
    w, h = (float(v) for v in image_size)
    s = min(w, h)
    return np.array([(w - s) / 2.0, (h - s) / 2.0, (w + s) / 2.0, (h + s) / 2.0])


def choose_box(
    image_size: tuple[int, int],
    bbox: np.ndarray | None = None,
    mask: np.ndarray | None = None,
    config: CropConfig = CropConfig(),
    rng: np.random.Generator | None = None,
) -> np.ndarray:
    """The square crop box for one image of size (W, H).

    Object box: ``bbox`` if given, else the mask's bounding box; squared and enlarged by
    ``config.scale`` (or, with ``rng``, jittered: scale from ``config.jitter_scale``, shift). Without
    either (or with an empty mask) the centre square of the image, not enlarged (jitter then scales
    it by the drawn scale over ``config.scale``)."""
    if bbox is None and mask is not None:
        bbox = bbox_from_mask(mask, config.mask_threshold)
    if bbox is None:
        tight, base = center_square(image_size), config.scale
    else:
        tight, base = square_box(bbox), 1.0
    side = tight[2] - tight[0]
    if side <= 0:
        raise ValueError(f"empty object box {np.asarray(bbox).tolist()}")
    if rng is None:
        scale, shift = config.scale / base, np.zeros(2)
    else:
        scale = rng.uniform(*config.jitter_scale) / base
        shift = rng.uniform(-config.jitter_shift, config.jitter_shift, size=2) * side
    centre = (tight[:2] + tight[2:]) / 2.0 + shift
    half = side * scale / 2.0
    return np.concatenate([centre - half, centre + half])


def crop_image(image: np.ndarray, box: np.ndarray, size: int = 224, nearest: bool = False) -> np.ndarray:
    """Resample the square ``box`` of ``image`` (H, W[, C]) to (size, size[, C]) float32, zeros outside.

    Crop pixel (r, c) is the image at (x0 + (c + 0.5) a, y0 + (r + 0.5) b), a = (x1 - x0)/size,
    b = (y1 - y0)/size, bilinearly; when shrinking (a or b > 1) the region is first area-averaged
    (``cv2.INTER_AREA``) by that factor so the result is not aliased. ``nearest`` (masks) samples
    the nearest pixel without averaging.
    """
    x0, y0, x1, y1 = (float(v) for v in box)
    if not (x1 > x0 and y1 > y0):
        raise ValueError(f"empty crop box {[x0, y0, x1, y1]}")
    img = np.asarray(image)
    img = img.astype(np.float32) if img.dtype != np.float32 else img
    h, w = img.shape[:2]
    a, b = (x1 - x0) / size, (y1 - y0) / size
    margin = 2 + math.ceil(max(a, b))
    ix0, iy0 = min(max(math.floor(x0) - margin, 0), w), min(max(math.floor(y0) - margin, 0), h)
    ix1, iy1 = min(max(math.ceil(x1) + margin, 0), w), min(max(math.ceil(y1) + margin, 0), h)
    out_shape = (size, size) + img.shape[2:]
    if ix1 <= ix0 or iy1 <= iy0:
        return np.zeros(out_shape, dtype=np.float32)
    region = np.ascontiguousarray(img[iy0:iy1, ix0:ix1])
    sx = sy = 1.0
    factor = max(a, b)
    if factor > 1 and not nearest:
        rw, rh = region.shape[1], region.shape[0]
        nw, nh = max(1, round(rw / factor)), max(1, round(rh / factor))
        region = cv2.resize(region, (nw, nh), interpolation=cv2.INTER_AREA)
        sx, sy = rw / nw, rh / nh
    # dst (c, r) -> region continuous point ((x0 - ix0 + (c + 0.5) a) / sx) -> array index (that - 0.5)
    M = np.array([
        [a / sx, 0.0, (x0 - ix0 + 0.5 * a) / sx - 0.5],
        [0.0, b / sy, (y0 - iy0 + 0.5 * b) / sy - 0.5],
    ])
    flags = (cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR) | cv2.WARP_INVERSE_MAP
    out = cv2.warpAffine(region, M, (size, size), flags=flags, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return out.reshape(out_shape).astype(np.float32, copy=False)


def normalize_image(image: np.ndarray) -> np.ndarray:
    """uint8-range RGB (..., 3) values 0..255 -> float32 (x / 255 - MEAN) / STD in [-1, 1]."""
    return ((np.asarray(image, dtype=np.float32) / 255.0 - MEAN) / STD).astype(np.float32)


def full_to_crop(points: np.ndarray, box: np.ndarray, size: int = 224) -> np.ndarray:
    """Full-image pixel coordinates (..., 2) -> crop pixel coordinates of an S x S crop of ``box``."""
    box = np.asarray(box, dtype=np.float64)
    return (np.asarray(points, dtype=np.float64) - box[:2]) * size / (box[2:] - box[:2])
