"""Photometric augmentation of real-photo crops: colour jitter, Gaussian blur, Gaussian pixel noise.

Each part runs with its own probability and draws its strength from a range (``PhotoAugConfig``); every
draw comes from the ``np.random.Generator`` passed in, so a crop's augmentation is a pure function of
(crop, generator state). Inputs and outputs are uint8 (H, W, 3) RGB.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

LUMA = np.array([0.299, 0.587, 0.114], dtype=np.float32)  # ITU-R 601 grey weights (RGB)


@dataclass(frozen=True)
class PhotoAugConfig:
    """Probabilities and ranges. Jitter factors are drawn from [1 - x, 1 + x] (brightness, contrast,
    saturation); ``hue`` is the largest shift as a fraction of the hue circle; ``blur_sigma`` in crop
    pixels; ``noise_std`` in 0..255 units."""

    jitter_prob: float = 0.8
    brightness: float = 0.3
    contrast: float = 0.3
    saturation: float = 0.3
    hue: float = 0.03
    blur_prob: float = 0.2
    blur_sigma: tuple[float, float] = (0.3, 1.5)
    noise_prob: float = 0.2
    noise_std: tuple[float, float] = (2.0, 8.0)


def _grey(image: np.ndarray) -> np.ndarray:
    """(H, W, 3) float32 -> (H, W, 1) luminance."""
    return (image @ LUMA)[..., None]


def _shift_hue(image: np.ndarray, shift: float) -> np.ndarray:
    """Rotate the hue of a float32 0..255 RGB image by ``shift`` of the full circle."""
    hsv = cv2.cvtColor(np.clip(image, 0.0, 255.0) / 255.0, cv2.COLOR_RGB2HSV)  # H in degrees
    hsv[..., 0] = np.mod(hsv[..., 0] + 360.0 * shift, 360.0)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB) * 255.0


def color_jitter(image: np.ndarray, rng: np.random.Generator, config: PhotoAugConfig) -> np.ndarray:
    """Brightness, contrast, saturation and hue changes (in that order) of a float32 0..255 image."""
    b, c, s = (rng.uniform(1.0 - x, 1.0 + x) for x in (config.brightness, config.contrast, config.saturation))
    hue = rng.uniform(-config.hue, config.hue)
    out = image * b
    mean = _grey(out).mean()
    out = (out - mean) * c + mean
    grey = _grey(out)
    out = (out - grey) * s + grey
    return _shift_hue(out, hue) if hue else out


def augment_photo(image: np.ndarray, rng: np.random.Generator,
                  config: PhotoAugConfig = PhotoAugConfig()) -> np.ndarray:
    """A uint8 (H, W, 3) crop -> its augmented copy (uint8): colour jitter, then blur, then noise, each
    with its probability."""
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"expected a uint8 (H, W, 3) image, got {image.dtype} {image.shape}")
    out = image.astype(np.float32)
    if rng.random() < config.jitter_prob:
        out = color_jitter(out, rng, config)
    if rng.random() < config.blur_prob:
        out = cv2.GaussianBlur(out, (0, 0), sigmaX=rng.uniform(*config.blur_sigma))
    if rng.random() < config.noise_prob:
        out = out + rng.normal(0.0, rng.uniform(*config.noise_std), size=out.shape).astype(np.float32)
    return to_uint8(out)


def to_uint8(image: np.ndarray) -> np.ndarray:
    """A float 0..255 image (e.g. ``crops.crop_image``'s output) -> uint8, rounded and clipped."""
    return np.clip(np.rint(image), 0, 255).astype(np.uint8)
