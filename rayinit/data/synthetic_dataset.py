"""On-the-fly synthetic training scenes (``rayinit.data.synthetic.synthesize``) as N-view samples."""

from __future__ import annotations

import numpy as np

from rayinit.data import STYLES
from rayinit.data.crops import CropConfig
from rayinit.data.scene_dataset import DEFAULT_CROP, MultiViewDataset, make_sample
from rayinit.data.synthetic import synthesize


class SyntheticDataset(MultiViewDataset):
    """``length`` procedural scenes rendered on demand (infinite-style: make ``length`` as large as the
    training run needs). Sample i renders the scene of ``scene_seed(i)`` with N = ``num_views(i)``
    views at ``render_size``; both depend on (seed, epoch, i) only, so workers are deterministic and
    never render the same scene twice. Scene seeds are 63-bit draws, disjoint in practice from the
    small seeds of the held-out split written by ``rayinit synth``. Crops jitter with ``augment``.
    ``style``: the scene style (``rayinit.data.synthetic.STYLES``); ``sample(index, max_arc_deg)`` limits
    the views' angular spread (``rayinit.data.synthetic.limit_arc``).
    """

    def __init__(
        self, length: int = 1_000_000, n_views: int | tuple[int, int] = (2, 8), seed: int = 0,
        augment: bool = True, crop: CropConfig = DEFAULT_CROP, grid: int = 16, render_size: int = 224,
        rig: str | None = None, photo_dir=None, style: str = "floating",
    ) -> None:
        super().__init__(n_views, seed, augment, crop, grid)
        if length < 1:
            raise ValueError(f"length must be >= 1, got {length}")
        if style not in STYLES:
            raise ValueError(f"unknown scene style {style!r}; expected one of {STYLES}")
        self.length, self.render_size, self.rig, self.photo_dir = length, render_size, rig, photo_dir
        self.style = style

    def __len__(self) -> int:
        return self.length

    def scene_seed(self, index: int) -> int:
        """The synthesize() seed of sample ``index`` (63-bit, from (seed, epoch, index))."""
        hi, lo = np.random.SeedSequence([self.seed, self.epoch, index, 2]).generate_state(2, np.uint32)
        return (int(hi) << 31) ^ int(lo)

    def __getitem__(self, index: int) -> dict:
        return self.sample(index)

    def sample(self, index: int, max_arc_deg: float | None = None) -> dict:
        """Sample ``index``, its views at most ``max_arc_deg`` apart from the first (None: no limit)."""
        if not 0 <= index < len(self):
            raise IndexError(index)
        seed = self.scene_seed(index)
        views = synthesize(seed, self.num_views(index), size=self.render_size, rig=self.rig,
                           photo_dir=self.photo_dir, style=self.style, max_arc_deg=max_arc_deg)
        boxes = [None if np.isnan(b).any() else b for b in views.boxes]
        sample = make_sample(list(views.images), views.cameras, f"synth-{seed:016x}", bboxes=boxes,
                             crop=self.crop, grid=self.grid, rng=self.rng(index) if self.augment else None)
        sample["scene_seed"] = seed
        return sample
