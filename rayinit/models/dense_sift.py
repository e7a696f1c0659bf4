"""Dense SIFT: a frozen, hand-crafted backbone (no parameters) giving features on the ray grid.

A model backbone (model config ``"backbone": {"name": "sift"}``); not the pipeline's pycolmap SIFT
features (``rayinit run --features sift``, ``rayinit.stages.sfm.features``) nor the OpenCV SIFT matches that
check cameras against images (``rayinit.epipolar.opencv_sift_matches``).

At every cell centre of the g x g grid and for every support width in ``scales`` (in cells; OpenCV's
keypoint size for the same window is width / 6): an upright SIFT descriptor (4 x 4 spatial bins x 8
orientations, bilinear binning in space and angle, Gaussian window of sigma 2 bins, Lowe's 0.2
clipping) in RootSIFT form (L1-normalised, square root). Written in torch, batched: the blurred grey
image's gradients are split into 8 orientation maps, which two matrix products per scale pool into
every cell's bins at once. It matches OpenCV's ``SIFT.compute`` at the same keypoints closely
(tests/test_sift_backbone.py) in about a quarter of its time (1.3 vs 5.5 ms for a 112 px crop and
three scales, one thread).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from rayinit.models.feature_cache import FeatureCache

ORIENTATIONS = 8
SPATIAL = 4  # spatial bins per side
DESCRIPTOR_DIM = ORIENTATIONS * SPATIAL**2  # 128
COLOUR_DIM = 6  # RGB mean and standard deviation per cell
GREY_WEIGHTS = (0.299, 0.587, 0.114)  # OpenCV's RGB -> grey
CLIP = 0.2  # Lowe's clipping of the unit descriptor


@functools.lru_cache(maxsize=64)
def pooling_matrix(size: int, grid: int, cells: float) -> Tensor:
    """(grid * 4, size): the weight of each pixel of one image axis in each cell's 4 spatial bins.

    Bin m of cell j has width w = cells * size / (4 grid) and centre (j + 1/2) size / grid - 1/2 +
    (m - 3/2) w (pixel centres at integers); a pixel's weight is the tent max(0, 1 - |x - centre| / w)
    (bilinear binning) times exp(-(m - 3/2)^2 / 8), the window of sigma 2 bins taken at the bin centre.
    """
    c = size / grid
    w = cells * c / SPATIAL
    m = torch.arange(SPATIAL, dtype=torch.float64) - (SPATIAL - 1) / 2
    centres = (torch.arange(grid, dtype=torch.float64)[:, None] + 0.5) * c - 0.5 + m * w
    x = torch.arange(size, dtype=torch.float64)
    tent = (1 - (x - centres[..., None]).abs() / w).clamp_min(0)
    window = torch.exp(-(m**2) / (2 * (SPATIAL / 2) ** 2))
    return (tent * window[:, None]).reshape(grid * SPATIAL, size).float()


def _binomial_blur(x: Tensor) -> Tensor:
    """[1, 2, 1] / 4 along both axes (variance 1/2 px^2), edges replicated."""
    x = F.pad(x, (1, 1, 1, 1), mode="replicate")
    x = (x[..., :-2] + 2 * x[..., 1:-1] + x[..., 2:]) / 4
    return (x[..., :-2, :] + 2 * x[..., 1:-1, :] + x[..., 2:, :]) / 4


def orientation_maps(grey: Tensor) -> Tensor:
    """Grey images (B, 1, H, W) -> (B, 8, H, W): the gradient magnitude (central differences after a
    blur of sigma 1 px) shared between the two orientation bins nearest its angle, linearly."""
    g = F.pad(_binomial_blur(_binomial_blur(grey)), (1, 1, 1, 1), mode="replicate")
    dx = g[..., 1:-1, 2:] - g[..., 1:-1, :-2]
    dy = g[..., :-2, 1:-1] - g[..., 2:, 1:-1]  # y up, as OpenCV's SIFT
    o = torch.atan2(dy, dx).remainder_(2 * math.pi).mul_(ORIENTATIONS / (2 * math.pi))  # [0, 8]
    bins = torch.arange(ORIENTATIONS, dtype=o.dtype, device=o.device).view(1, -1, 1, 1)
    weights = (o - bins).abs_().neg_().add_(1).clamp_min_(0)
    weights[:, :1] += (o - (ORIENTATIONS - 1)).clamp_min_(0)  # between bin 7 and bin 0 (= 8)
    return weights.mul_(torch.sqrt(dx * dx + dy * dy))


def dense_rootsift(images: Tensor, grid: int, scales: Sequence[float]) -> Tensor:
    """Crops (B, 3, H, W) in [-1, 1] -> (B, 128 * len(scales), g, g): per scale, every cell's RootSIFT
    descriptor (entries >= 0, unit L2 norm; zero where its window has no gradient), spatial bins
    row-major, then orientations, as OpenCV's layout."""
    B, _, H, W = images.shape
    grey = sum(wt * (images[:, i : i + 1] + 1) / 2 for i, wt in enumerate(GREY_WEIGHTS))
    maps = orientation_maps(grey)
    out = []
    for cells in scales:
        rows, cols = pooling_matrix(H, grid, cells).to(maps), pooling_matrix(W, grid, cells).to(maps)
        h = (rows @ maps @ cols.T).reshape(B, ORIENTATIONS, grid, SPATIAL, grid, SPATIAL)
        h = h.permute(0, 2, 4, 3, 5, 1).reshape(B, grid, grid, DESCRIPTOR_DIM)
        h = F.normalize(h, dim=-1).clamp_max_(CLIP)
        out.append(F.normalize(h, p=1, dim=-1).sqrt_())
    return torch.cat(out, dim=-1).permute(0, 3, 1, 2)


def colour_stats(images: Tensor, grid: int) -> Tensor:
    """Crops (B, 3, H, W) -> (B, 6, g, g): each cell's RGB mean (in [-1, 1]) and standard deviation."""
    mean = F.adaptive_avg_pool2d(images, grid)
    var = F.adaptive_avg_pool2d(images * images, grid) - mean * mean
    return torch.cat([mean, var.clamp_min(0).sqrt()], dim=1)


class DenseSift(nn.Module):
    """Frozen backbone: crops (B, 3, S, S) in [-1, 1] -> (B, 128 * len(scales) + 6, g, g), the dense
    RootSIFT descriptors of every scale, then the cells' colour statistics.

    Fixed normalisation: descriptors are scaled by sqrt(128), so that each has unit RMS per entry; the
    colour means and standard deviations lie in [-1, 1] and [0, 1] as they are. No parameters or
    buffers: nothing of it is in a model's state dict. ``cache_size`` > 0 memoises the features of that
    many recent crops (``FeatureCache``): worth it where crops repeat (a fixed training set), not for
    fresh renders, whose hashing costs more than it saves.
    """

    frozen = True

    def __init__(self, grid: int, scales: Sequence[float] = (1, 2, 4), cache_size: int = 0) -> None:
        super().__init__()
        if not isinstance(grid, int) or grid < 1:
            raise ValueError(f"grid must be a positive int, got {grid!r}")
        if (isinstance(scales, str) or not isinstance(scales, Sequence) or not scales
                or not all(isinstance(s, (int, float)) and math.isfinite(s) and s > 0 for s in scales)):
            raise ValueError(f"sift scales must be positive widths in cells (non-empty list), got {scales!r}")
        self.grid, self.scales = grid, tuple(float(s) for s in scales)
        self.feature_dim = DESCRIPTOR_DIM * len(self.scales) + COLOUR_DIM
        self.cache = FeatureCache(cache_size)

    @torch.no_grad()
    def forward(self, images: Tensor) -> Tensor:
        return self.cache(images, self._compute)

    def _compute(self, images: Tensor) -> Tensor:
        x = images.float()
        with torch.autocast(x.device.type, enabled=False):
            sift = dense_rootsift(x, self.grid, self.scales) * math.sqrt(DESCRIPTOR_DIM)
            out = torch.cat([sift, colour_stats(x, self.grid)], dim=1)
        return out.to(images.dtype)
