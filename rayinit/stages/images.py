"""Stage 1: load and validate an image folder; write the processing copies every later stage reads.

Rules (each one tested):

- Images: the files of IMAGES_DIR (not sub-folders, not hidden files) whose suffix is one of
  ``IMAGE_SUFFIXES`` (any case), in sorted file-name order. A missing folder, no images, or fewer than
  two usable images is an error.
- Unreadable or corrupt files (no read permission, truncated, not an image, a broken or looping
  symlink) are skipped with a warning as long as at least two good images remain; so are unusable
  ones (shorter side of the processing copy under ``MIN_SIDE`` px, or every pixel the same colour:
  nothing to match, nothing for the model to see) and identical files (same bytes, keeping the first
  in name order: a duplicate adds no view and gives SfM a zero-baseline pair). Skipped files are
  listed in ``ImageSet.skipped`` and in report.json. A file is identified (its header) and its size
  checked against its pixel count before it is read in full, and hashed in chunks, so a huge junk file
  costs neither memory nor time. A file name that is not valid UTF-8 is skipped too: transforms.json
  and COLMAP models cannot hold it.
- Processing copies have internal names (``0003.png``, or ``0003.jpg`` for a link to the original:
  the file's index), so no name of the folder can collide with them or make them too long.
- EXIF orientation is applied: every stage sees the image upright, as a viewer shows it, and the
  reported poses and intrinsics are in the pixels of that upright original. Outputs hold upright
  copies (``export``), so downstream tools need not know about EXIF.
- The EXIF 35 mm equivalent focal length, where a file has one, is kept (``InputImage.exif_focal``):
  it is the focal prior of SfM and of images placed by the learned prediction.
- Grayscale, palette, 16-bit and RGBA/LA images are supported: processing copies are 8-bit RGB,
  transparency composited on white.
- Images whose longer side exceeds ``max_size`` are downscaled for processing (SfM, prediction,
  refinement); K is scaled back to the original pixels at export (``InputImage.scale``), so nothing
  outside this package sees the processing size.
- Object boxes (``--bboxes``, read strictly by ``rayinit.io.bboxes``: a JSON list of [x0, y0, x1, y1],
  one per image file in sorted file-name order, or an object {file name: box}; or ``--masks DIR``: a
  mask per image with the same stem) are given in the pixels of the file as stored, before EXIF
  orientation (the format of the RayDiffusion example files, whose masks are stored that way too);
  they are rotated with the image. A mask already the size of the upright image is used as it is. A
  box must overlap its image and reach at most one image size beyond it, and be at least
  ``MIN_BOX_SIDE`` px on each side.
  A mask that is not a readable image is bad input (an error, as a bad bbox file).
"""

from __future__ import annotations

import hashlib
import logging
import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image, ImageOps
from tqdm import tqdm

from rayinit.io.atomic import FULL_ERRNOS, DiskFull
from rayinit.io.bboxes import read_bboxes

log = logging.getLogger("rayinit")

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")
SYMLINK_FORMATS = ("JPEG", "PNG")  # formats the SfM reader takes as they are (no copy needed)
EXIF_ORIENTATION = 0x0112
MIN_SIDE = 16  # px, shorter side of a processing copy
MIN_BOX_SIDE = 4  # px of the stored image, shorter side of an object box (--bboxes)
# a file larger than its pixels at this many bytes each (RGBA, 16 bits) plus this much metadata is junk
MAX_BYTES_PER_PIXEL = 8
SLACK_BYTES = 64 << 20

confs = {
    # max_size: longer side of the processing copies; max_pixels: refuse larger images (memory)
    "default": {"max_size": 1600, "max_pixels": 250_000_000, "duplicates": "skip", "boxes_frame": "stored"},
    "fast": {"max_size": 800, "max_pixels": 250_000_000, "duplicates": "skip", "boxes_frame": "stored"},
    # an existing COLMAP workspace: keypoints are in the stored pixels, so no rotation, no downscaling
    "colmap": {"max_size": None, "max_pixels": 250_000_000, "duplicates": "keep", "boxes_frame": "stored",
               "exif": False, "link_always": True},
}


class Unusable(ValueError):
    """A readable image that cannot be used (too small, uniform)."""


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
    focal_35mm: float | None = None  # EXIF FocalLengthIn35mmFilm (mm), if the file has it

    @property
    def exif_focal(self) -> float | None:
        """Focal length in work pixels from the EXIF 35 mm equivalent (36 mm along the longer side)."""
        return None if not self.focal_35mm else self.focal_35mm / 36.0 * max(self.work_size)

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
    def boxes(self) -> list[np.ndarray | None] | None:
        """Object boxes in work pixels (None where unknown), or None if no image has one."""
        boxes = [im.box for im in self.images]
        return boxes if any(b is not None for b in boxes) else None


# ----------------------------------------------------------------------------------------------------
# listing and validation


def list_images(folder: str | os.PathLike) -> list[Path]:
    """Image files of ``folder`` (suffix in IMAGE_SUFFIXES, any case; no hidden files), sorted by name.

    Broken and looping symlinks with an image suffix are listed too (the loader skips them loudly).
    """
    folder = Path(folder)
    if not folder.exists():
        raise FileNotFoundError(f"image folder {folder} does not exist")
    if not folder.is_dir():
        raise ValueError(f"{folder} is not a folder (pass the folder holding the photos)")
    try:
        entries = list(folder.iterdir())
    except OSError as err:
        raise ValueError(f"cannot read the image folder {folder}: {err.strerror or err}") from None
    files = sorted(p for p in entries if (p.is_file() or (p.is_symlink() and not p.exists()))
                   and not p.name.startswith(".") and p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise ValueError(f"{folder} holds no images (looked for {', '.join(IMAGE_SUFFIXES)})")
    return files


def _find_mask(masks_dir: Path, image: Path) -> Path | None:
    for suffix in (".png", ".PNG", ".jpg", ".jpeg", ".JPG", ".bmp", ".tif", ".tiff", ".webp"):
        p = masks_dir / f"{image.stem}{suffix}"
        if p.is_file():
            return p
    p = masks_dir / f"{image.name}.png"
    return p if p.is_file() else None


# ----------------------------------------------------------------------------------------------------
# EXIF orientation


def orient_points(xy: np.ndarray, orientation: int, stored_size: tuple[int, int]) -> np.ndarray:
    """Continuous pixel coordinates (M, 2) of the stored image (W, H) -> those of the EXIF-upright image
    (the transposition ``PIL.ImageOps.exif_transpose`` applies); pixel edges map to pixel edges."""
    x, y = np.asarray(xy, dtype=np.float64).reshape(-1, 2).T
    W, H = stored_size
    maps = {1: (x, y), 2: (W - x, y), 3: (W - x, H - y), 4: (x, H - y), 5: (y, x), 6: (H - y, x),
            7: (H - y, W - x), 8: (y, W - x)}
    return np.stack(maps.get(orientation, (x, y)), axis=1)


def orient_box(box: np.ndarray, orientation: int, stored_size: tuple[int, int]) -> np.ndarray:
    """A box [x0, y0, x1, y1] in stored pixels -> the same region in the upright image."""
    corners = orient_points(np.array([[box[0], box[1]], [box[2], box[3]]]), orientation, stored_size)
    return np.concatenate([corners.min(axis=0), corners.max(axis=0)])


def _focal_35mm(img: Image.Image) -> float | None:
    try:
        value = float(img.getexif().get_ifd(0x8769).get(0xA405) or 0)
    except Exception:  # malformed EXIF
        return None
    return value if 8 <= value <= 2000 else None


def _orientation(img: Image.Image) -> int:
    try:
        value = int(img.getexif().get(EXIF_ORIENTATION, 1))
    except Exception:  # malformed EXIF: treat as upright
        return 1
    return value if 1 <= value <= 8 else 1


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


# ----------------------------------------------------------------------------------------------------
# the stage


def _first_line(err: BaseException) -> str:
    return str(err).splitlines()[0] if str(err).strip() else type(err).__name__


def _work_size(size: tuple[int, int], max_size: int | None) -> tuple[int, int]:
    W, H = size
    if max_size is None or max(W, H) <= max_size:
        return W, H
    s = max_size / max(W, H)
    return max(1, round(W * s)), max(1, round(H * s))


def shown_name(name: str) -> str:
    """A file name as text that can be printed and stored: bytes that are not UTF-8 as ``\\xff``."""
    return os.fsencode(name).decode("utf-8", "backslashreplace")


def _identify(path: Path, conf: dict) -> None:
    """Read the header only and refuse a file far larger than its pixels can need (junk behind a valid
    header), before anything reads the whole file. Raises OSError / ValueError if bad."""
    with Image.open(path) as img:
        W, H = img.size
        if W * H > conf["max_pixels"]:
            raise ValueError(f"{W} x {H} pixels is more than the limit {conf['max_pixels']}")
    size, most = path.stat().st_size, W * H * MAX_BYTES_PER_PIXEL + SLACK_BYTES
    if size > most:
        raise ValueError(f"the file has {size:,} bytes, more than {W} x {H} pixels can need ({most:,}): "
                         "not a plain image file")


def file_digest(path: Path) -> str:
    """SHA-1 of a file, read in chunks (memory does not grow with the file)."""
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha1").hexdigest()


def plain_8bit(path: Path) -> bool:
    """True if the image file decodes as 8-bit RGB, L or RGBA, as nerfstudio's and gsplat's loaders
    expect (CMYK, palette, 16-bit, LA, ... do not)."""
    with Image.open(path) as img:
        args = img.tile[0].args if img.tile else ""
        rawmode = args[0] if isinstance(args, tuple) and args else args  # 'RGB;16B': a 16-bit PNG
        return img.mode in ("RGB", "L", "RGBA") and "16" not in str(rawmode)


def _load_one(path: Path, work_dir: Path, conf: dict, index: int) -> InputImage:
    """Decode, validate and write the processing copy of one image (``index``: the file's place, its
    internal name). Raises OSError / ValueError if bad."""
    use_exif = conf.get("exif", True)
    with Image.open(path) as img:
        stored = img.size
        fmt, mode = img.format, img.mode
        if stored[0] * stored[1] > conf["max_pixels"]:
            raise ValueError(f"{stored[0]} x {stored[1]} pixels is more than the limit {conf['max_pixels']}")
        orientation = _orientation(img) if use_exif else 1
        focal = _focal_35mm(img)
        upright = (stored[1], stored[0]) if orientation in (5, 6, 7, 8) else stored
        work_size = _work_size(upright, conf["max_size"])
        stored_work = (work_size[1], work_size[0]) if orientation in (5, 6, 7, 8) else work_size
        if fmt == "JPEG" and work_size != upright:
            img.draft("RGB", stored_work)  # fast DCT-domain downscale, never below the target size
        if min(work_size) < MIN_SIDE:
            raise Unusable(f"too small ({upright[0]} x {upright[1]} pixels; the processing copy needs "
                           f"at least {MIN_SIDE} px on its shorter side)")
        img.load()  # full decode: raises on truncated / corrupt data
        extrema = img.getextrema()
        if all(lo == hi for lo, hi in (extrema if isinstance(extrema[0], tuple) else [extrema])):
            raise Unusable("featureless (every pixel has the same value)")
        keep = conf.get("link_always", False) or (work_size == upright and orientation == 1
                                                   and fmt in SYMLINK_FORMATS and mode in ("RGB", "L"))
        internal = f"{index:04d}{path.suffix if keep else '.png'}"
        work = work_dir / (path.name if conf.get("link_always", False) else internal)
        if keep:
            os.symlink(path.absolute(), work)
        else:
            out = ImageOps.exif_transpose(img) if orientation != 1 else img.copy()
            out = to_rgb(out)
            if out.size != work_size:
                out = out.resize(work_size, Image.Resampling.LANCZOS)
            out.save(work, format="PNG", compress_level=1)
    return InputImage(path.name, path.absolute(), upright, orientation, work, work_size, mode,
                      focal_35mm=focal)


def _mask_box(mask_path: Path, image: InputImage, stored: tuple[int, int]) -> np.ndarray | None:
    """The object box of a mask, in work pixels (None for an empty mask)."""
    from rayinit.data.crops import bbox_from_mask

    try:
        with Image.open(mask_path) as m:
            m.load()
            size = m.size
            arr = np.asarray(m.convert("L"))
    except (OSError, SyntaxError, Image.DecompressionBombError) as err:  # bad input, not a failed run
        raise ValueError(f"mask {mask_path} is not a readable image ({_first_line(err)})") from None
    if size == stored and image.rotated:
        box = bbox_from_mask(arr)
        box = None if box is None else orient_box(box, image.orientation, stored)
    elif size == image.size:
        box = bbox_from_mask(arr)
    else:
        raise ValueError(f"mask {mask_path} is {size[0]} x {size[1]} but its image {image.name} is "
                         f"{image.size[0]} x {image.size[1]}")
    return None if box is None else box / np.tile(image.scale, 2)


def _checked_box(given: np.ndarray, image: InputImage, stored: tuple[int, int], frame: str, name: str
                 ) -> np.ndarray:
    """A --bboxes box [x0, y0, x1, y1] (pixels of the stored file where ``frame`` is "stored", else of the
    upright image) in processing pixels; ValueError where it lies outside the image, reaches more than
    one image size beyond it, or is smaller than ``MIN_BOX_SIDE`` a side."""
    box = orient_box(given, image.orientation, stored) if frame == "stored" and image.rotated else given
    W, H = image.size
    if box[2] <= 0 or box[3] <= 0 or box[0] >= W or box[1] >= H:
        raise ValueError(f"bbox of {name} {given.tolist()} lies outside the {stored[0]} x {stored[1]} image")
    if box[0] < -W or box[1] < -H or box[2] > 2 * W or box[3] > 2 * H:
        raise ValueError(f"bbox of {name} {given.tolist()} reaches more than one image size beyond the "
                         f"{stored[0]} x {stored[1]} image")
    if min(box[2] - box[0], box[3] - box[1]) < MIN_BOX_SIDE:
        raise ValueError(f"bbox of {name} {given.tolist()} is {box[2] - box[0]:.3g} x {box[3] - box[1]:.3g} "
                         f"px; a box needs at least {MIN_BOX_SIDE} px a side")
    return box / np.tile(image.scale, 2)


def main(
    conf: dict, images_dir: str | os.PathLike, work_dir: str | os.PathLike,
    bboxes: str | os.PathLike | None = None, masks: str | os.PathLike | None = None,
) -> ImageSet:
    """Load IMAGES_DIR into ``work_dir`` (processing copies: upright, RGB, at most ``max_size``); see the
    module docstring for the rules. ``bboxes`` a JSON file or ``masks`` a folder give object boxes."""
    conf = {**confs["default"], **conf}
    if bboxes is not None and masks is not None:
        raise ValueError("give object boxes either as a bbox file or as a masks folder, not both")
    files = list_images(images_dir)
    boxes = read_bboxes(bboxes, files, strict=True) if bboxes is not None else None
    masks_dir = Path(masks) if masks is not None else None
    if masks_dir is not None and masks_dir.exists() and not masks_dir.is_dir():
        raise ValueError(f"masks folder {masks_dir} is a file: --masks takes the folder holding one mask per "
                         "image (--bboxes a JSON file)")
    if masks_dir is not None and not masks_dir.is_dir():
        raise FileNotFoundError(f"masks folder {masks_dir} does not exist")
    work_dir = Path(work_dir)
    work_dir.mkdir(parents=True, exist_ok=True)
    result = ImageSet([], Path(images_dir).absolute(), work_dir)

    def skip(path: Path, reason: str) -> None:
        name = shown_name(path.name)
        result.skipped.append({"name": name, "reason": reason})
        result.warnings.append(f"skipped {name}: {reason}")
        log.warning("skipped %s: %s", name, reason)

    digests: dict[str, str] = {}
    for k, path in enumerate(tqdm(files, desc="images", unit="img", disable=None, leave=False)):
        if shown_name(path.name) != path.name:
            skip(path, "the file name is not valid UTF-8 (transforms.json and COLMAP models cannot hold it): "
                 "rename the file")
            continue
        limit, Image.MAX_IMAGE_PIXELS = Image.MAX_IMAGE_PIXELS, conf["max_pixels"]
        try:
            with warnings.catch_warnings():  # PIL's DecompressionBombWarning: refused below, one line
                warnings.simplefilter("ignore", Image.DecompressionBombWarning)
                _identify(path, conf)
                digest = file_digest(path)
                twin = digests.get(digest) if conf["duplicates"] != "keep" else None
                image = _load_one(path, work_dir, conf, k) if twin is None else None
        except Unusable as err:
            skip(path, str(err))
            continue
        except OSError as err:
            if err.errno in FULL_ERRNOS:  # the work folder's disk, not the image
                raise DiskFull(work_dir, err.errno) from None
            skip(path, f"unreadable ({_first_line(err)})")
            continue
        except (ValueError, SyntaxError, Image.DecompressionBombError) as err:
            skip(path, f"unreadable ({_first_line(err)})")
            continue
        finally:
            Image.MAX_IMAGE_PIXELS = limit
        if image is None:
            if conf["duplicates"] == "error":
                raise ValueError(f"{path.name} is identical to {twin}")
            skip(path, f"identical to {twin}")
            continue
        digests.setdefault(digest, path.name)
        stored = (image.size[1], image.size[0]) if image.orientation in (5, 6, 7, 8) else image.size
        if boxes is not None:
            image.box = _checked_box(boxes[k], image, stored, conf["boxes_frame"], path.name)
        elif masks_dir is not None:
            mask_path = _find_mask(masks_dir, path)
            if mask_path is None:
                result.warnings.append(f"no mask for {path.name} in {masks_dir}: centre crop used")
                log.warning("no mask for %s in %s: centre crop used", path.name, masks_dir)
            else:
                image.box = _mask_box(mask_path, image, stored)
                if image.box is None:
                    result.warnings.append(f"mask of {path.name} is empty: centre crop used")
        result.images.append(image)
    if len(result.images) < 2:
        if len(files) == 1:
            raise ValueError(f"{images_dir} holds one image ({files[0].name}); camera poses need at least 2")
        reasons = "; ".join(f"{s['name']}: {s['reason']}" for s in result.skipped[:4])
        raise ValueError(f"{images_dir}: only {len(result.images)} usable image(s) of {len(files)}, need at "
                         f"least 2 ({reasons})")
    return result
