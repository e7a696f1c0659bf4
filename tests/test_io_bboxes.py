"""The one reader of object box files: strict (--bboxes) and lenient (a scene folder's bboxes.json)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from rayinit.io.bboxes import read_bboxes

IMAGES = [Path("scene/images/c.png"), Path("scene/images/a.png"), Path("scene/images/b.png")]  # unsorted
BOXES = {"a.png": [0, 0, 10, 10], "b.png": [1, 1, 9, 9], "c.png": [2, 2, 8, 8]}


def write(tmp_path: Path, content) -> Path:
    path = tmp_path / "bboxes.json"
    path.write_text(json.dumps(content))
    return path


def by_image(boxes) -> dict:
    return {p.name: None if b is None else b.tolist() for p, b in zip(IMAGES, boxes, strict=True)}


@pytest.mark.parametrize("content", [
    [BOXES["a.png"], BOXES["b.png"], BOXES["c.png"]],  # sorted file-name order
    BOXES, {"a": BOXES["a.png"], "images/b.png": BOXES["b.png"], "c.png": BOXES["c.png"]},
    {"bboxes": BOXES}, {"bboxes": [BOXES["a.png"], BOXES["b.png"], BOXES["c.png"]]},
])
@pytest.mark.parametrize("strict", [True, False])
def test_every_format_gives_each_image_its_box(tmp_path, content, strict):
    boxes = read_bboxes(write(tmp_path, content), IMAGES, strict=strict)
    assert by_image(boxes) == BOXES


def test_lenient_takes_what_is_missing_as_no_box_strict_refuses(tmp_path):
    assert read_bboxes(tmp_path / "bboxes.json", IMAGES, strict=False) is None
    with pytest.raises(FileNotFoundError, match="does not exist"):
        read_bboxes(tmp_path / "bboxes.json", IMAGES)
    with pytest.raises(ValueError, match="is a folder: --bboxes takes a JSON file"):
        read_bboxes(tmp_path, IMAGES)
    path = write(tmp_path, {"a.png": BOXES["a.png"], "c.png": None})
    assert by_image(read_bboxes(path, IMAGES, strict=False)) == {**BOXES, "b.png": None, "c.png": None}
    with pytest.raises(ValueError, match=f"bbox file {path}: no box for b.png$"):
        read_bboxes(path, IMAGES)
    path = write(tmp_path, [BOXES["a.png"], None, [None] * 4])  # [null] * 4: rayinit synth's empty mask
    assert by_image(read_bboxes(path, IMAGES, strict=False)) == {**BOXES, "b.png": None, "c.png": None}
    with pytest.raises(ValueError, match=r"box 1 \(b.png\) must be \[x0, y0, x1, y1\].*got None"):
        read_bboxes(path, IMAGES)


@pytest.mark.parametrize("strict", [True, False])
def test_a_bad_file_or_box_is_an_error_either_way(tmp_path, strict):
    cases = [
        ([[0, 0, 1, 1]] * 2, "has 2 boxes but the folder has 3 images"),
        ([BOXES["a.png"], [5, 5, 1, 1], BOXES["c.png"]], r"box 1 \(b.png\) must be"),
        ([BOXES["a.png"], [0, True, 5, 5], BOXES["c.png"]], r"box 1 \(b.png\) must be"),
        ({"a.png": [0, 0, np.inf, 1]}, "no box for b.png, c.png" if strict else r"box 0 \(a.png\) must be"),
        (7, "expected a JSON list"),
    ]
    for content, message in cases:
        path = write(tmp_path, content)
        with pytest.raises(ValueError, match=message):
            read_bboxes(path, IMAGES, strict=strict)
    (tmp_path / "bboxes.json").write_text("{not json")
    with pytest.raises(ValueError, match="invalid JSON"):
        read_bboxes(tmp_path / "bboxes.json", IMAGES, strict=strict)
