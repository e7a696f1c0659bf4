"""Object box files (``--bboxes``, a scene folder's ``bboxes.json``): one [x0, y0, x1, y1] per image, pixels.

The JSON holds a list with one box per image in sorted file-name order, or an object keyed by file name
(or stem, or ``images/<name>``), either one optionally under a ``"bboxes"`` key. No box: null, or
[null, null, null, null] (``rayinit synth`` for an empty mask).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from rayinit.jsonfile import has_bool, read_json

_ABSENT = object()  # an image without an entry in an object of boxes


def _lookup(data: dict, image: Path):
    """The entry of ``image`` in an object keyed by file name, stem or ``images/<name>``, else _ABSENT."""
    keys = (image.name, image.stem, f"images/{image.name}")
    return next((data[key] for key in keys if key in data), _ABSENT)


def _no_box(box) -> bool:
    return box is None or (isinstance(box, list) and len(box) == 4 and all(v is None for v in box))


def _box(box, path: Path, rank: int, image: Path) -> np.ndarray:
    """``box`` as a float array; ValueError unless it is [x0, y0, x1, y1], finite, with x1 > x0, y1 > y0."""
    try:
        if has_bool(box):
            raise TypeError
        b = np.asarray(box, dtype=np.float64)
    except (TypeError, ValueError):
        b = np.zeros(0)
    if b.shape != (4,) or not np.isfinite(b).all() or b[2] <= b[0] or b[3] <= b[1]:
        raise ValueError(f"bbox file {path}: box {rank} ({image.name}) must be [x0, y0, x1, y1] with "
                         f"x1 > x0, y1 > y0; got {box!r}")
    return b


def read_bboxes(path: str | os.PathLike, images: Sequence[str | os.PathLike], strict: bool = True
                ) -> list[np.ndarray | None] | None:
    """The box of each of ``images`` (their sorted names give the list order) from the JSON file ``path``.

    ``strict`` (a ``--bboxes`` file): every image has a box, else ValueError / FileNotFoundError naming
    the file. Lenient (a scene folder's ``bboxes.json``): None for a missing file, None for an image with
    no box or none in the file. Either way a box given must be finite with x1 > x0 and y1 > y0.
    """
    path, images = Path(path), [Path(p) for p in images]
    if not path.is_file():
        if not strict:
            return None
        if path.is_dir():
            raise ValueError(f"bbox file {path} is a folder: --bboxes takes a JSON file (--masks a folder)")
        raise FileNotFoundError(f"bbox file {path} does not exist")
    data = read_json(path, "bbox file")
    if isinstance(data, dict) and "bboxes" in data:
        data = data["bboxes"]
    order = sorted(range(len(images)), key=lambda i: images[i].name)
    if isinstance(data, dict):
        data = [_lookup(data, images[i]) for i in order]
        missing = [images[i].name for i, box in zip(order, data, strict=True) if box is _ABSENT]
        if strict and missing:
            raise ValueError(f"bbox file {path}: no box for {', '.join(missing[:5])}")
        data = [None if box is _ABSENT else box for box in data]
    if not isinstance(data, list):
        raise ValueError(f"bbox file {path}: expected a JSON list of [x0, y0, x1, y1] boxes")
    if len(data) != len(images):
        raise ValueError(f"bbox file {path} has {len(data)} boxes but the folder has {len(images)} images "
                         "(one box per image, in sorted file-name order)")
    boxes: list[np.ndarray | None] = [None] * len(images)
    for rank, i in enumerate(order):
        if strict or not _no_box(data[rank]):
            boxes[i] = _box(data[rank], path, rank, images[i])
    return boxes
