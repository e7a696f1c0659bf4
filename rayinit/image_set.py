"""The image set every stage reads (``ImageSet``, one ``InputImage`` per usable photo), as the images stage
(``rayinit.stages.images``) builds it, and the image-file helpers two stages share (``to_rgb``,
``plain_8bit``: the processing copies and the exported images).

Sizes are (W, H) in pixels; ``InputImage.size`` the upright original (the pixels poses are reported in),
``work_size`` the processing copy every stage works on.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image

DEFAULT_FOCAL = 1.2  # COLMAP's focal prior without EXIF, times the longer side



@dataclass
class InputImage:
    """One usable input image. Sizes are (W, H); ``size`` is the upright original (the pixels poses are
    reported in), ``work_size`` the processing copy at ``work``; ``box`` an object box in work pixels."""

    name: str
    source: Path
    size: tuple[int, int]
    orientation: int
    work: Path
    work_size: tuple[int, int]
    mode: str
    box: np.ndarray | None = None
    focal_35mm: float | None = None  # EXIF FocalLengthIn35mmFilm (mm) within the accepted range, else None
    make: str | None = None  # EXIF make and model (grouping into cameras)
    model: str | None = None
    exif_note: str | None = None  # why a focal tag the file has is not used
    camera: int = 0  # the camera group (``rayinit.stages.images.group_cameras``)

    @property
    def exif_focal(self) -> float | None:
        """Focal length in work pixels from the EXIF 35 mm equivalent (36 mm along the longer side)."""
        return None if not self.focal_35mm else self.focal_35mm / 36.0 * max(self.work_size)

    @property
    def prior_focal(self) -> float:
        """The focal prior in work pixels: the EXIF focal, else DEFAULT_FOCAL x the longer side."""
        return self.exif_focal or DEFAULT_FOCAL * max(self.work_size)

    @property
    def focal_prior(self) -> str:
        """Where ``prior_focal`` comes from: "exif" or "default"."""
        return "exif" if self.focal_35mm else "default"

    @property
    def work_name(self) -> str:
        """The processing copy's file name (the image name in the COLMAP database)."""
        return self.work.name

    @property
    def scale(self) -> np.ndarray:
        """(sx, sy): original pixels per processing pixel; K_original = diag(sx, sy, 1) K_work."""
        return np.array([self.size[0] / self.work_size[0], self.size[1] / self.work_size[1]])

    @property
    def rotated(self) -> bool:
        return self.orientation not in (0, 1)


@dataclass
class ImageSet:
    """The usable images of a folder, in sorted name order, plus what was skipped and why."""

    images: list[InputImage]
    root: Path
    work_dir: Path
    skipped: list[dict] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.images)

    def __getitem__(self, i: int) -> InputImage:
        return self.images[i]

    def __iter__(self):
        return iter(self.images)

    @property
    def names(self) -> list[str]:
        return [im.name for im in self.images]

    @property
    def work_names(self) -> list[str]:
        return [im.work_name for im in self.images]

    def index(self, work_name: str) -> int:
        """Index of the image whose processing copy is ``work_name`` (a COLMAP database name)."""
        return self.work_names.index(work_name)

    @property
    def cameras(self) -> list[int]:
        """The camera group of every image (``rayinit.stages.images.group_cameras``)."""
        return [im.camera for im in self.images]

    @property
    def boxes(self) -> list[np.ndarray | None] | None:
        """Object boxes in work pixels (None where unknown), or None if no image has one."""
        boxes = [im.box for im in self.images]
        return boxes if any(b is not None for b in boxes) else None

    def rgb_arrays(self) -> list[np.ndarray]:
        """The processing copies as (H, W, 3) uint8 RGB arrays, in order (what a learned predictor reads)."""
        arrays = []
        for image in self.images:
            with Image.open(image.work) as img:
                arrays.append(np.asarray(img.convert("RGB")))
        return arrays



def to_rgb(img: Image.Image) -> Image.Image:
    """8-bit RGB; transparency composited on white, 16-bit / float grey scaled to 0..255."""
    if img.mode in ("I;16", "I;16B", "I;16L", "I", "F"):
        a = np.asarray(img, dtype=np.float64)
        hi = a.max() if a.size and a.max() > 255 else 255.0
        img = Image.fromarray(np.clip(a * (255.0 / max(hi, 1.0)), 0, 255).astype(np.uint8), "L")
    if img.mode == "P":
        img = img.convert("RGBA" if "transparency" in img.info else "RGB")
    if img.mode in ("RGBA", "LA", "PA", "RGBa"):
        rgba = img.convert("RGBA")
        white = Image.new("RGBA", rgba.size, (255, 255, 255, 255))
        return Image.alpha_composite(white, rgba).convert("RGB")
    return img.convert("RGB")


def plain_8bit(path: Path) -> bool:
    """True if the image file decodes as 8-bit RGB, L or RGBA, as nerfstudio's and gsplat's loaders
    expect (CMYK, palette, 16-bit, LA, ... do not)."""
    with Image.open(path) as img:
        args = img.tile[0].args if img.tile else ""
        rawmode = args[0] if isinstance(args, tuple) and args else args  # 'RGB;16B': a 16-bit PNG
        return img.mode in ("RGB", "L", "RGBA") and "16" not in str(rawmode)
