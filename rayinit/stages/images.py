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
- The focal prior (``InputImage.prior_focal``, ``focal_prior``): the EXIF 35 mm equivalent focal length
  (``FocalLengthIn35mmFilm``, read by ``read_exif`` from the Exif IFD or, where some writers put it,
  IFD0) where it lies within ``EXIF_FOCAL_RANGE_MM``, else COLMAP's 1.2 x the longer side. A tag outside
  the range, or EXIF that cannot be parsed, is not used and named in a warning (``InputImage.exif_note``).
  Later stages give this prior to pycolmap explicitly (they never let pycolmap read EXIF of its own).
- Cameras (``--camera``, ``group_cameras``): images that come from one camera share one camera model.
  ``auto``: images of the same size with the same EXIF make, model and 35 mm focal (or the same size and
  no such EXIF) form one group; ``shared``: every image of one size in one group (images of several
  sizes are an error); ``per-image``: a camera per image. ``InputImage.camera`` is the group (0, 1, ...
  in order of first image).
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
from pathlib import Path

import numpy as np
from PIL import Image, ImageOps
from tqdm import tqdm

from rayinit.image_set import DEFAULT_FOCAL, ImageSet, InputImage, to_rgb
from rayinit.io.atomic import FULL_ERRNOS, DiskFull
from rayinit.io.bboxes import read_bboxes

log = logging.getLogger("rayinit")

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")
SYMLINK_FORMATS = ("JPEG", "PNG")  # formats the SfM reader takes as they are (no copy needed)
EXIF_ORIENTATION = 0x0112
EXIF_IFD, FOCAL_35MM, MAKE, MODEL = 0x8769, 0xA405, 0x010F, 0x0110
# 35 mm equivalent focal lengths (mm) rayinit takes as a prior: 10 mm is a fisheye's, 1000 mm a long
# telephoto's; a tag outside (0, 65535, a 2000 mm "equivalent" of a mis-set writer) is ignored, named
EXIF_FOCAL_RANGE_MM = (10.0, 1000.0)
CAMERA_MODES = ("auto", "shared", "per-image")
MIN_SIDE = 16  # px, shorter side of a processing copy
MIN_BOX_SIDE = 4  # px of the stored image, shorter side of an object box (--bboxes)
# a file larger than its pixels at this many bytes each (RGBA, 16 bits) plus this much metadata is junk
MAX_BYTES_PER_PIXEL = 8
SLACK_BYTES = 64 << 20

confs = {
    # max_size: longer side of the processing copies; max_pixels: refuse larger images (memory)
    # camera: the grouping of images into cameras (CAMERA_MODES, group_cameras)
    "default": {"max_size": 1600, "max_pixels": 250_000_000, "duplicates": "skip", "boxes_frame": "stored",
                "camera": "auto"},
    "fast": {"max_size": 800, "max_pixels": 250_000_000, "duplicates": "skip", "boxes_frame": "stored",
             "camera": "auto"},
    # an existing COLMAP workspace: keypoints are in the stored pixels, so no rotation, no downscaling
    "colmap": {"max_size": None, "max_pixels": 250_000_000, "duplicates": "keep", "boxes_frame": "stored",
               "exif": False, "link_always": True, "camera": "auto"},
}


class Unusable(ValueError):
    """A readable image that cannot be used (too small, uniform)."""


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


def find_mask(masks_dir: Path, image: Path) -> Path | None:
    """The mask of ``image`` in ``masks_dir``: the file of the same stem with an image suffix (None)."""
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


def _text(value) -> str | None:
    if isinstance(value, bytes):
        value = value.decode("utf-8", "replace")
    value = str(value).strip("\x00 ").strip() if value is not None else ""
    return value or None


def read_exif(img: Image.Image) -> tuple[float | None, str | None, str | None, str | None]:
    """The one reader of EXIF camera facts: (35 mm equivalent focal in mm within EXIF_FOCAL_RANGE_MM,
    make, model, note). The focal tag is read from the Exif IFD, else from IFD0; ``note`` says why a tag
    the file has is not used (out of range, not a number, EXIF that cannot be parsed), else None."""
    try:
        exif = img.getexif()
        make, model = _text(exif.get(MAKE)), _text(exif.get(MODEL))
        raw = exif.get_ifd(EXIF_IFD).get(FOCAL_35MM)
        if raw is None:
            raw = exif.get(FOCAL_35MM)
    except Exception as err:  # malformed EXIF: Pillow raises many kinds
        return None, None, None, f"its EXIF cannot be parsed ({_first_line(err)})"
    if raw is None:  # EXIF bytes of which Pillow parsed no tag (it only warns): damaged
        damaged = len(img.info.get("exif") or b"") > 8 and not len(exif)
        return None, make, model, ("its EXIF cannot be parsed (no tag could be read)" if damaged else None)
    try:
        value = float(raw[0] if isinstance(raw, tuple) else raw)
    except (TypeError, ValueError, IndexError, ZeroDivisionError):
        return None, make, model, f"its EXIF FocalLengthIn35mmFilm {raw!r} is not a number"
    lo, hi = EXIF_FOCAL_RANGE_MM
    if not lo <= value <= hi:
        return None, make, model, (f"its EXIF FocalLengthIn35mmFilm {value:g} mm lies outside "
                                   f"{lo:g}-{hi:g} mm")
    return value, make, model, None


def _orientation(img: Image.Image) -> int:
    try:
        value = int(img.getexif().get(EXIF_ORIENTATION, 1))
    except Exception:  # malformed EXIF: treat as upright
        return 1
    return value if 1 <= value <= 8 else 1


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


def _load_one(path: Path, work_dir: Path, conf: dict, index: int) -> InputImage:
    """Decode, validate and write the processing copy of one image (``index``: the file's place, its
    internal name). Raises OSError / ValueError if bad."""
    use_exif = conf.get("exif", True)
    with Image.open(path) as img:
        stored = img.size
        fmt, mode = img.format, img.mode
        if stored[0] * stored[1] > conf["max_pixels"]:
            raise ValueError(f"{stored[0]} x {stored[1]} pixels is more than the limit {conf['max_pixels']}")
        focal, make, model, note = read_exif(img)  # first: the one place that reads damaged EXIF
        orientation = _orientation(img) if use_exif else 1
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
                      focal_35mm=focal, make=make, model=model, exif_note=note)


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


def group_cameras(images: list[InputImage], mode: str) -> None:
    """Set ``camera`` of every image (groups numbered in order of first image) by ``mode`` (module
    docstring; measured in BENCHMARKS.md section 10). ValueError for an unknown mode, or ``shared`` with
    images of several sizes."""
    if mode not in CAMERA_MODES:
        raise ValueError(f"unknown camera mode {mode!r}: choose from {', '.join(CAMERA_MODES)}")
    if mode == "shared" and len({im.size for im in images}) > 1:
        sizes = {}
        for im in images:
            sizes.setdefault(im.size, im.name)
        listed = ", ".join(f"{name} is {w} x {h}" for (w, h), name in list(sizes.items())[:3])
        raise ValueError(f"--camera shared needs images of one size, but {listed}: use --camera auto or "
                         "per-image")
    keys: dict[object, int] = {}
    for k, im in enumerate(images):
        key = {"auto": (im.size, im.make, im.model, im.focal_35mm), "shared": im.size, "per-image": k}[mode]
        im.camera = keys.setdefault(key, len(keys))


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
                # damaged EXIF: Pillow warns ("Corrupt EXIF data"); read_exif names it in one line
                warnings.filterwarnings("ignore", category=UserWarning, module=r"PIL\.")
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
        _attach_box(image, path, boxes[k] if boxes is not None else None, masks_dir, conf, result)
        result.images.append(image)
    if len(result.images) < 2:
        if len(files) == 1:
            raise ValueError(f"{images_dir} holds one image ({files[0].name}); camera poses need at least 2")
        reasons = "; ".join(f"{s['name']}: {s['reason']}" for s in result.skipped[:4])
        raise ValueError(f"{images_dir}: only {len(result.images)} usable image(s) of {len(files)}, need at "
                         f"least 2 ({reasons})")
    _cameras(result, conf["camera"])
    return result


def _attach_box(image: InputImage, path: Path, given: np.ndarray | None, masks_dir: Path | None, conf: dict,
                result: ImageSet) -> None:
    """The object box of ``image`` from its --bboxes entry (``given``) or its mask in ``masks_dir``."""
    stored = (image.size[1], image.size[0]) if image.orientation in (5, 6, 7, 8) else image.size
    if given is not None:
        image.box = _checked_box(given, image, stored, conf["boxes_frame"], path.name)
    elif masks_dir is not None:
        mask_path = find_mask(masks_dir, path)
        if mask_path is None:
            result.warnings.append(f"no mask for {path.name} in {masks_dir}: centre crop used")
            log.warning("no mask for %s in %s: centre crop used", path.name, masks_dir)
        else:
            image.box = _mask_box(mask_path, image, stored)
            if image.box is None:
                result.warnings.append(f"mask of {path.name} is empty: centre crop used")


def _cameras(result: ImageSet, mode: str) -> None:
    """Group the images into cameras (``group_cameras``) and warn, one line each, of focal tags not used."""
    group_cameras(result.images, mode)
    for im in result.images:
        if im.exif_note:
            message = f"{im.name}: {im.exif_note}; its focal prior is {DEFAULT_FOCAL:g} x the longer side"
            result.warnings.append(message)
            log.warning("%s", message)
