"""cameras.png's drawing (rayinit.drawing): captions that never overlap at 2-50 images, the view's axes,
and what is drawn where."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image, ImageColor

from rayinit import drawing


def captions(n: int) -> list[tuple[str, str]]:
    return [(f"{i}: IMG_20240101_123456_some_long_camera_name_{i:04d}.jpg" + (" (left out)" if i % 3 else ""),
             "SfM incremental_fewview, checked, 12.62 px") for i in range(n)]


def overlap(a, b) -> bool:
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


@pytest.mark.parametrize("n", [2, 3, 5, 8, 24, 50])
def test_captions_stay_inside_their_cells_and_apart(n):
    cells = drawing.layout(captions(n))
    assert len(cells) == n
    boxes = []
    for cell in cells:
        x0, y0, x1, y1 = cell.box
        assert drawing.GRID[0] <= x0 < x1 <= drawing.GRID[2] and drawing.GRID[1] <= y0 < y1 <= drawing.GRID[3]
        assert cell.font_size >= drawing.MIN_FONT
        for b in cell.caption_boxes():
            assert x0 <= b[0] and b[2] <= x1 and y0 <= b[1] and b[3] <= y0 + cell.caption_height
            boxes.append(b)
    for i in range(len(boxes)):
        for j in range(i + 1, len(boxes)):
            assert not overlap(boxes[i], boxes[j]), (i, j)
    for a in range(n):
        for b in range(a + 1, n):
            assert not overlap(cells[a].box, cells[b].box)


def test_short_captions_keep_their_text_and_the_largest_type():
    cells = drawing.layout([("0: a.jpg", "SfM incremental, checked, 0.50 px"), ("1: b.jpg", "no points")])
    assert cells[0].lines == ("0: a.jpg", "SfM incremental, checked, 0.50 px")
    assert cells[0].font_size == drawing.MAX_FONT


def test_long_names_are_cut_in_the_middle():
    name = "0: " + "x" * 300 + "_end.jpg"
    line = drawing.layout([(name, "d")] * 50)[0].lines[0]
    assert line.startswith("0: x") and line.endswith(".jpg") and "..." in line and len(line) < len(name)


def test_view_axes_are_a_rotation_and_follow_matplotlibs_angles():
    A = drawing.view_axes(30.0, 22.0)
    assert np.allclose(A @ A.T, np.eye(3), atol=1e-12) and np.isclose(np.linalg.det(A), 1.0)
    A0 = drawing.view_axes(0.0, 0.0)
    assert np.allclose(A0[2], [1, 0, 0]) and np.allclose(A0[1], [0, 0, 1])  # looking along -x, z up


def colored(img: Image.Image, color: str, box) -> int:
    px = np.asarray(img.crop(box)).reshape(-1, 3)
    return int(np.all(px == ImageColor.getrgb(color), axis=1).sum())


def frustum(written: bool, color: str = "#1f77b4") -> drawing.Frustum:
    line = np.array([[0, 0, 0], [1, -0.5, -0.5], [1, 0.5, -0.5], [0, 0, 0], [1, 0.5, 0.5], [1, -0.5, 0.5],
                     [0, 0, 0]], dtype=float)
    return drawing.Frustum(3, line, np.zeros(3), color, written)


def test_frustums_points_and_legend_land_in_the_view():
    img = drawing.canvas()
    points = np.random.default_rng(0).normal(size=(200, 3)) * 0.2 + [3, 0, 0]
    drawing.draw_view(img, [frustum(True)], points, np.full((200, 3), [250, 10, 10], np.uint8), -60.0, 22.0,
                      [("#1f77b4", "refined by BA: 1")])
    assert colored(img, "#1f77b4", drawing.VIEW) > 100  # the frustum and the legend swatch
    assert colored(img, "#fa0a0a", drawing.VIEW) > 200  # points drawn 3 x 3 px
    assert colored(img, "#fa0a0a", drawing.GRID) == 0  # nothing outside the view


def test_left_out_frustums_are_dashed():
    solid, dashed = drawing.canvas(), drawing.canvas()
    drawing.draw_view(solid, [frustum(True)], np.zeros((0, 3)), np.zeros((0, 3), np.uint8), -60.0, 22.0, [])
    drawing.draw_view(dashed, [frustum(False)], np.zeros((0, 3)), np.zeros((0, 3), np.uint8), -60.0, 22.0, [])
    n_solid, n_dashed = colored(solid, "#1f77b4", drawing.VIEW), colored(dashed, "#1f77b4", drawing.VIEW)
    assert 0.4 * n_solid < n_dashed < 0.85 * n_solid


def test_thumbnails_are_framed_in_their_colour(tmp_path):
    img = drawing.canvas()
    cells = drawing.layout(captions(4))
    thumbs = [Image.new("RGB", (256, 192), (0, 0, 255)) for _ in range(4)]
    drawing.draw_thumbnails(img, thumbs, cells, ["#2ca02c", "#d62728", "#2ca02c", "#9467bd"], [True] * 4)
    for cell, color in zip(cells, ["#2ca02c", "#d62728", "#2ca02c", "#9467bd"], strict=True):
        assert colored(img, color, cell.box) > 200
        assert colored(img, "#0000ff", cell.box) > 1000
    drawing.save_png(img, tmp_path / "c.png")
    with Image.open(tmp_path / "c.png") as png:
        assert png.size == drawing.SIZE
