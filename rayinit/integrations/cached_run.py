"""A cached ``rayinit run`` of a photo folder and the images a NeRF should train on, for plugins.

Nothing here imports nerfstudio (``rayinit.integrations.nerfstudio`` wraps it), so it is tested in the
default suite.

- ``resolve(data, options)``: a rayinit output folder (``report.json`` + ``transforms.json``) is used as
  it is; a photo folder is posed once by ``rayinit.run.main`` into ``CACHE_DIR/KEY`` (default
  ``default_cache_dir()``: ``$XDG_CACHE_HOME/rayinit/runs``, else ``~/.cache/rayinit/runs``; never
  inside the photo folder, which ``rayinit run`` refuses as an output), ``KEY`` a digest of the images'
  bytes, the options, the bytes of the bbox file and of the masks, the model's files (name, size,
  modification time) and the rayinit version. A later call with the same key loads that folder; any
  change gives a new key and a new run (old folders stay until deleted).
- ``load(out_dir, keep_unsupported)``: the posed images of an output folder (cameras world-to-camera,
  OpenCV axes, K in pixels of the images in ``OUT/images``, as ``rayinit.io.read_transforms`` gives
  them), with images whose pose is an unsupported learned guess left out unless kept.

An image is unsupported when its report entry says ``"supported": false``, or has a ``confidence`` of
``"unsupported"`` or ``"unanchored"`` (a string, or a dict with that ``"level"``); without either field,
when its pose source is ``"rays"`` (the learned prediction with no match that bundle adjustment could
use). Where no image is supported (``rayinit run`` exits ``confidence.NO_SUPPORT``), ``load`` raises
``NoSupportedPose``, also with ``keep_unsupported``: there is nothing but guesses to train on.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from PIL import Image

from rayinit import __version__
from rayinit.io import read_transforms
from rayinit.scene import Scene
from rayinit.stages.export.confidence import DROPPED, NO_SUPPORT
from rayinit.stages.images import find_mask, list_images

KEY_LENGTH = 16
# EXIF orientation -> the PIL transposition that makes a stored image upright (as ImageOps.exif_transpose)
_T = Image.Transpose
UPRIGHT = {2: _T.FLIP_LEFT_RIGHT, 3: _T.ROTATE_180, 4: _T.FLIP_TOP_BOTTOM, 5: _T.TRANSPOSE, 6: _T.ROTATE_270,
           7: _T.TRANSVERSE, 8: _T.ROTATE_90}


@dataclass(frozen=True)
class RunOptions:
    """The options of ``rayinit run`` a plugin exposes (same names and defaults as the command line)."""

    mode: str = "auto"
    sfm: str = "auto"
    features: str | None = None
    refine: bool = True
    bboxes: Path | None = None
    masks: Path | None = None
    model: str = "default"
    method: str = "diffusion"
    samples: int = 1
    guidance: str = "final"
    steps: int | None = None
    device: str = "cpu"
    seed: int = 0
    fast: bool = False

    @classmethod
    def from_config(cls, config: Any) -> RunOptions:
        """The options from any object with attributes of these names (a plugin's config)."""
        return cls(**{name: getattr(config, name) for name in cls.__dataclass_fields__})

    def main_kwargs(self) -> dict:
        """Keyword arguments of ``rayinit.run.main`` for these options."""
        kwargs = asdict(self)
        kwargs["refine_poses"] = kwargs.pop("refine")
        kwargs["sfm_strategy"] = kwargs.pop("sfm")
        kwargs["conf"] = "fast" if kwargs.pop("fast") else "default"
        kwargs["unsupported"] = "keep"  # the cache holds every pose; ``load`` leaves the guesses out
        return kwargs


def _digest(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _folder_files(folder: Path) -> list[Path]:
    return sorted(p for p in folder.rglob("*") if p.is_file() and not p.name.startswith("."))


def cache_key(images_dir: str | os.PathLike, options: RunOptions) -> str:
    """The digest that names the cached run of ``images_dir`` with ``options`` (module docstring). It does not
    depend on where the folder is or on modification times of the images."""
    facts: dict[str, Any] = {"rayinit": __version__, "options": {k: v if not isinstance(v, Path) else None
                                                                  for k, v in asdict(options).items()}}
    facts["images"] = [[p.name, _digest(p)] for p in list_images(images_dir)]
    if options.bboxes is not None:
        facts["bboxes"] = _digest(Path(options.bboxes))
    if options.masks is not None:
        masks = Path(options.masks)
        facts["masks"] = [[p.relative_to(masks).as_posix(), _digest(p)] for p in _folder_files(masks)]
    model = Path(options.model)
    if model.exists():
        files = _folder_files(model) if model.is_dir() else [model]
        facts["model_files"] = [[p.name, p.stat().st_size, p.stat().st_mtime_ns] for p in files]
    text = json.dumps(facts, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:KEY_LENGTH]


def is_output(folder: str | os.PathLike) -> bool:
    """Whether ``folder`` is a rayinit output folder (what ``rayinit run -o`` writes)."""
    folder = Path(folder)
    return (folder / "report.json").is_file() and (folder / "transforms.json").is_file()


@dataclass
class Resolved:
    """Where the posed data is and how it got there: ``how`` is "output" (given), "cached" or "ran"."""

    out_dir: Path
    how: str


def default_cache_dir() -> Path:
    """Where cached runs go unless a plugin says otherwise: ``$XDG_CACHE_HOME/rayinit/runs`` (else
    ``~/.cache/rayinit/runs``); the key names the images, so one folder serves every photo folder."""
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "rayinit" / "runs"


def resolve(data: str | os.PathLike, options: RunOptions,
            cache_dir: str | os.PathLike | None = None) -> Resolved:
    """The rayinit output for ``data`` (an output folder or a photo folder), running rayinit only when no
    cached run with the same key exists."""
    from rayinit import run

    data = Path(data)
    if not data.is_dir():
        raise FileNotFoundError(f"{data} is not a folder: pass a folder of photos or a rayinit output folder")
    if is_output(data):
        return Resolved(data, "output")
    out = Path(cache_dir if cache_dir is not None else default_cache_dir()) / cache_key(data, options)
    if is_output(out):
        return Resolved(out, "cached")
    run.setup_logging()
    run.main(data, out, **options.main_kwargs())
    return Resolved(out, "ran")


def is_supported(record: dict) -> bool:
    """Whether a report.json image entry's pose has support beyond the learned guess (module docstring)."""
    if "supported" in record:
        return bool(record["supported"])
    confidence = record.get("confidence")
    if isinstance(confidence, dict):
        confidence = confidence.get("level")
    if isinstance(confidence, str):
        return confidence not in DROPPED
    return record.get("source") != "rays"


class NoSupportedPose(ValueError):
    """An output folder where no pose is supported by the images: only learned guesses to train on."""


@dataclass
class Loaded:
    """The images to train on: ``scene`` (cameras world-to-camera OpenCV, K in pixels of ``scene.images``),
    their report entries, the full report, and the names of the unsupported images left out."""

    scene: Scene
    records: list[dict]
    report: dict
    left_out: list[str]


def load(out_dir: str | os.PathLike, keep_unsupported: bool = False) -> Loaded:
    """The posed images of a rayinit output folder, unsupported ones left out unless ``keep_unsupported``."""
    out_dir = Path(out_dir)
    report = json.loads((out_dir / "report.json").read_text())
    scene = read_transforms(out_dir / "transforms.json")
    records = {r["name"]: r for r in report["images"]}
    names = [Path(p).name for p in scene.images]
    missing = [n for n in names if n not in records]
    if missing:
        raise ValueError(f"{out_dir}: report.json has no entry for {', '.join(missing[:3])}")
    supported = [i for i, n in enumerate(names) if is_supported(records[n])]
    outcome = report.get("outcome")  # the run's own verdict (export.confidence.outcome); older reports: none
    if (outcome["no_pose_supported"] if outcome else not supported):
        raise NoSupportedPose(
            f"{out_dir}: no pose is supported by the images: all {len(names)} are learned guesses (rayinit "
            f"run exits {NO_SUPPORT} for this); not training on them, also with keep_unsupported. Add photos "
            "that overlap, or look at cameras.png there; to train on the guesses anyway, use nerfstudio-data "
            "on that folder")
    keep = list(range(len(names))) if keep_unsupported else supported
    left_out = [n for i, n in enumerate(names) if i not in keep]
    return Loaded(scene.subset(keep), [records[names[i]] for i in keep], report, left_out)


def mask_paths(masks_dir: str | os.PathLike, loaded: Loaded, upright_dir: str | os.PathLike) -> list[Path]:
    """One mask per loaded image from ``masks_dir`` (same stem), in the pixels of the upright image. As for
    ``rayinit run --masks``, the mask of an EXIF-rotated photo may be in the photo's stored orientation: it is
    then written upright to ``upright_dir`` (once). ValueError for a missing mask or one of another size."""
    masks_dir, out = Path(masks_dir), []
    for image, record in zip(loaded.scene.images, loaded.records, strict=True):
        mask = find_mask(masks_dir, Path(image))
        if mask is None:
            raise ValueError(f"no mask for {image.name} in {masks_dir} (nerfstudio needs one per image)")
        upright = (record["width"], record["height"])
        orientation = record.get("exif_orientation", 1)
        stored = upright[::-1] if orientation in (5, 6, 7, 8) else upright
        with Image.open(mask) as m:
            if orientation in UPRIGHT and m.size == stored:
                target = Path(upright_dir) / f"{image.stem}.png"
                if not target.is_file():
                    target.parent.mkdir(parents=True, exist_ok=True)
                    m.transpose(UPRIGHT[orientation]).save(target)
                mask = target
            elif m.size != upright:
                raise ValueError(f"mask {mask} is {m.size[0]} x {m.size[1]} but {image.name} is "
                                 f"{upright[0]} x {upright[1]}")
        out.append(mask)
    return out
