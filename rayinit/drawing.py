"""cameras.png drawn with Pillow (what it shows: ``rayinit.plots``): a 3-D view of camera frustums and
points (left), the input thumbnails with their captions (right), a title and a legend.

Pillow is already loaded for the images, and drawing with it costs a few tenths of a second, where
matplotlib's import alone took about a second of every run. The 3-D view is an orthographic projection
of display coordinates (z up) seen from ``azimuth`` / ``elevation`` (degrees, as matplotlib's
``view_init``). Every caption is fitted inside its own thumbnail cell (smaller type, then shortened), so
captions never run into each other, whatever the number of images.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw, ImageFont

SIZE = (1700, 900)
TITLE_H = 56
VIEW = (10, TITLE_H, 950, SIZE[1] - 10)  # left, top, right, bottom of the 3-D view
GRID = (965, TITLE_H, SIZE[0] - 10, SIZE[1] - 10)  # the thumbnails
BORDER = 4
MIN_FONT, MAX_FONT = 8, 14
LINE = 1.25  # caption line spacing, in font sizes


@functools.cache
def font(size: int) -> ImageFont.FreeTypeFont:
    """Pillow's own scalable font (no font file needed) at ``size`` px."""
    return ImageFont.load_default(size=size)


def text_width(text: str, size: int) -> float:
    return font(size).getlength(text)


def shorten(text: str, size: int, width: float, middle: bool = False) -> str:
    """``text`` cut (with "...", in the middle for file names) until it is at most ``width`` px wide."""
    if text_width(text, size) <= width:
        return text

    def cut(keep: int) -> str:
        if middle:
            return text[:(keep + 1) // 2] + "..." + text[len(text) - keep // 2:]
        return text[:keep] + "..."

    lo, hi = 0, len(text) - 1  # the most characters kept that fit: binary search (width grows with keep)
    while lo < hi:
        mid = (lo + hi + 1) // 2
        lo, hi = (mid, hi) if text_width(cut(mid), size) <= width else (lo, mid - 1)
    return cut(lo)


@dataclass(frozen=True)
class Cell:
    """One thumbnail's box (left, top, right, bottom) and its caption lines with their font size."""

    box: tuple[int, int, int, int]
    lines: tuple[str, ...]
    font_size: int

    @property
    def caption_height(self) -> int:
        return int(len(self.lines) * self.font_size * LINE) + 2

    def origins(self) -> list[tuple[float, float]]:
        """Where each caption line is drawn (its text's top left)."""
        return [(self.box[0] + 2, self.box[1] + k * self.font_size * LINE) for k in range(len(self.lines))]

    def caption_boxes(self) -> list[tuple[float, float, float, float]]:
        """The drawn extent of each caption line (left, top, right, bottom), from Pillow's own metrics."""
        out = []
        for (x, y), line in zip(self.origins(), self.lines, strict=True):
            x0, y0, x1, y1 = font(self.font_size).getbbox(line)
            out.append((x + x0, y + y0, x + x1, y + y1))
        return out


def grid_shape(n: int) -> tuple[int, int]:
    """(rows, columns) of the thumbnail grid: about 4:3 cells, one row up to three images."""
    cols = int(np.ceil(np.sqrt(n * 0.75))) if n > 3 else n
    return int(np.ceil(n / cols)), cols


def wrap(text: str, size: int, width: float, lines: int) -> list[str]:
    """``text`` broken at spaces into at most ``lines`` lines of at most ``width`` px (the last one
    shortened where the rest does not fit)."""
    out = [""]
    for word in text.split(" "):
        trial = f"{out[-1]} {word}".strip()
        if text_width(trial, size) <= width or not out[-1]:
            out[-1] = trial
        else:
            out.append(word)
    if len(out) > lines:
        out = [*out[:lines - 1], " ".join(out[lines - 1:])]
    return [shorten(line, size, width) for line in out]


def _fits(name: str, detail: str, size: int, width: float, height: float) -> bool:
    """Whether at ``size`` px the name fits one line and the detail two, all within ``height``."""
    lines = wrap(detail, size, width, 9)
    return (text_width(name, size) <= width and len(lines) <= 2 and "..." not in "".join(lines)
            and (1 + len(lines)) * size * LINE <= height)


def layout(captions: list[tuple[str, str]]) -> list[Cell]:
    """Cells of the thumbnail grid for (name line, detail) captions, in one type size for all: the size
    (8-14 px) at which three quarters of the captions fit whole (the name on one line, the detail on
    two, within a third of the cell's height); the others are shortened (names in the middle, details at
    the end)."""
    rows, cols = grid_shape(len(captions))
    left, top, right, bottom = GRID
    w, h = (right - left) / cols, (bottom - top) / rows
    boxes = [(int(left + c * w), int(top + r * h), int(left + (c + 1) * w) - 6, int(top + (r + 1) * h) - 6)
             for r, c in (divmod(i, cols) for i in range(len(captions)))]
    room = boxes[0][2] - boxes[0][0] - 4 if boxes else 0
    best = sorted(next((s for s in range(MAX_FONT, MIN_FONT - 1, -1) if _fits(name, detail, s, room, h / 3)),
                       MIN_FONT) for name, detail in captions)
    size = best[len(best) // 4] if best else MAX_FONT
    return [Cell(box, (shorten(name, size, room, middle=True), *wrap(detail, size, room, 2)), size)
            for box, (name, detail) in zip(boxes, captions, strict=True)]


def view_axes(azimuth: float, elevation: float) -> np.ndarray:
    """(3, 3): rows the screen's right, up and towards-the-viewer directions in display coordinates."""
    a, e = np.radians(azimuth), np.radians(elevation)
    toward = np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
    right = np.array([-np.sin(a), np.cos(a), 0.0])
    return np.stack([right, np.cross(toward, right), toward])


def _dashed(draw: ImageDraw.ImageDraw, xy: np.ndarray, color: str, width: int, dash: float = 9.0,
            gap: float = 6.0) -> None:
    """A dashed polyline (Pillow draws solid lines only)."""
    for a, b in zip(xy[:-1], xy[1:], strict=True):
        length = max(float(np.linalg.norm(b - a)), 1e-9)
        for s in np.arange(0.0, length, dash + gap):
            p, q = a + (b - a) * s / length, a + (b - a) * min(s + dash, length) / length
            draw.line([tuple(p), tuple(q)], fill=color, width=width)


def _outline(draw: ImageDraw.ImageDraw, box: tuple[float, float, float, float], color: str, solid: bool
             ) -> None:
    x0, y0, x1, y1 = box
    corners = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1], [x0, y0]], dtype=np.float64)
    if solid:
        draw.rectangle(box, outline=color, width=BORDER)
    else:
        _dashed(draw, corners, color, BORDER)


@dataclass
class Frustum:
    """One posed image in the 3-D view: its polyline (M, 3) and centre (3,) in display coordinates."""

    index: int
    line: np.ndarray
    center: np.ndarray
    color: str
    written: bool


def draw_view(img: Image.Image, frustums: list[Frustum], points: np.ndarray, colors: np.ndarray,
              azimuth: float, elevation: float, legend: list[tuple[str, str]]) -> None:
    """The 3-D view into ``VIEW``: points (far first), frustums (dashed where left out), their indices,
    and the legend (colour, text) at the top left."""
    draw = ImageDraw.Draw(img)
    left, top, right, bottom = VIEW
    draw.rectangle(VIEW, fill=(246, 246, 246), outline=(200, 200, 200))
    A = view_axes(azimuth, elevation)
    parts = [f.line for f in frustums] + ([points] if len(points) else [])
    if parts:
        flat = np.concatenate(parts) @ A[:2].T
        lo, hi = flat.min(axis=0), flat.max(axis=0)
        span = np.maximum(hi - lo, 1e-9)
        scale = 0.9 * min((right - left) / span[0], (bottom - top) / span[1])
        mid = (lo + hi) / 2

        def screen(p: np.ndarray) -> np.ndarray:
            q = (p @ A[:2].T - mid) * scale
            return np.stack([(left + right) / 2 + q[:, 0], (top + bottom) / 2 - q[:, 1]], axis=1)

        if len(points):
            order = np.argsort(points @ A[2])  # far first
            xy = np.round(screen(points[order])).astype(int)
            pixels = np.asarray(img).copy()
            for dx in (-1, 0, 1):
                for dy in (-1, 0, 1):
                    x, y = xy[:, 0] + dx, xy[:, 1] + dy
                    ok = (x > left) & (x < right) & (y > top) & (y < bottom)
                    pixels[y[ok], x[ok]] = colors[order][ok]
            img.paste(Image.fromarray(pixels))
            draw = ImageDraw.Draw(img)
        for f in frustums:
            xy = screen(f.line)
            if f.written:
                draw.line([tuple(p) for p in xy], fill=f.color, width=2, joint="curve")
            else:
                _dashed(draw, xy, f.color, 2)
        for f in frustums:  # indices over every line
            c = screen(f.center[None])[0]
            draw.text((c[0] + 5, c[1] - 18), str(f.index), fill=f.color, font=font(15), stroke_width=2,
                      stroke_fill="white")
    y = top + 10
    size = 14
    width = max([text_width("confidence", size)] + [text_width(t, size) for _, t in legend]) + 50
    draw.rectangle((left + 8, y - 4, left + 8 + width, y + 22 * (len(legend) + 1)), fill="white",
                   outline=(180, 180, 180))
    draw.text((left + 16, y), "confidence", fill="black", font=font(size))
    for color, text in legend:
        y += 22
        draw.line([(left + 16, y + 8), (left + 40, y + 8)], fill=color, width=4)
        draw.text((left + 48, y), text, fill="black", font=font(size))


def draw_thumbnails(img: Image.Image, thumbnails: list[Image.Image], cells: list[Cell], colors: list[str],
                    written: list[bool]) -> None:
    """Each thumbnail below its caption, fitted into its cell, framed in its level's colour (dashed where
    the image was left out)."""
    draw = ImageDraw.Draw(img)
    for thumb, cell, color, solid in zip(thumbnails, cells, colors, written, strict=True):
        for origin, line in zip(cell.origins(), cell.lines, strict=True):
            draw.text(origin, line, fill=color, font=font(cell.font_size))
        x0, y0, x1, y1 = cell.box[0], cell.box[1] + cell.caption_height, cell.box[2], cell.box[3]
        room = (max(x1 - x0 - 2 * BORDER, 1), max(y1 - y0 - 2 * BORDER, 1))
        fit = min(room[0] / thumb.width, room[1] / thumb.height)
        shown = thumb.resize((max(1, int(thumb.width * fit)), max(1, int(thumb.height * fit))))
        ox, oy = x0 + (x1 - x0 - shown.width) // 2, y0 + BORDER
        img.paste(shown, (ox, oy))
        frame = (ox - BORDER, oy - BORDER, ox + shown.width + BORDER - 1, oy + shown.height + BORDER - 1)
        _outline(draw, frame, color, solid)


def draw_title(img: Image.Image, title: str) -> None:
    draw = ImageDraw.Draw(img)
    size = 20
    while size > 10 and text_width(title, size) > SIZE[0] - 20:
        size -= 1
    title = shorten(title, size, SIZE[0] - 20)
    draw.text(((SIZE[0] - text_width(title, size)) / 2, 16), title, fill="black", font=font(size))


def save_png(img: Image.Image, path: Path) -> None:
    img.save(path, format="PNG", compress_level=1)  # level 6 costs 0.2 s more for 10 % fewer bytes


def canvas() -> Image.Image:
    return Image.new("RGB", SIZE, "white")
