"""cameras.png and cameras.html of a solution: the frustums of the posed images coloured by confidence
level, the sparse points, and (cameras.png) the input thumbnails with their captions.

The export stage decides what the pictures mark (``Marks``: each image's level and evidence, the levels'
labels and colours) and calls ``cameras_png`` / ``cameras_html``. Both show display coordinates: the
world rotated so that the cameras' mean up direction is +z. cameras.png is drawn with Pillow
(``rayinit.drawing``); cameras.html is a plotly figure written as plain dicts into a page that embeds
plotly.js from the installed plotly package, so that it opens offline.
"""

from __future__ import annotations

import importlib.util
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image, ImageOps

from rayinit import drawing
from rayinit.image_set import ImageSet
from rayinit.scene import Cameras
from rayinit.solution import Solution

SOURCE_LABELS = {"sfm": "SfM", "rays+ba": "rays + BA", "rays": "rays", "none": "no pose"}
NO_POSE = "#7f7f7f"


@dataclass(frozen=True)
class Marks:
    """What the pictures say of each image: ``levels`` its confidence level (None: no pose), ``evidence``
    the words behind it (captions, hover text); per level, in the legend's order, ``labels`` and
    ``colors``."""

    levels: list[str | None]
    evidence: list[str]
    labels: dict[str, str]
    colors: dict[str, str]


def _display_frame(R: np.ndarray, centers: np.ndarray) -> np.ndarray:
    """A rotation (3, 3) taking world to display axes (``R`` world-to-camera OpenCV): the cameras' mean up
    direction (-y of OpenCV cameras) becomes +z, so rigs look upright in the plots."""
    up = -R[:, 1, :].mean(axis=0)
    if np.linalg.norm(up) < 1e-6:
        return np.eye(3)
    z = up / np.linalg.norm(up)
    fwd = R[:, 2, :].mean(axis=0)
    x = np.cross(fwd, z) if np.linalg.norm(np.cross(fwd, z)) > 1e-6 else np.cross([1.0, 0, 0], z)
    if np.linalg.norm(x) < 1e-6:
        x = np.cross([0, 1.0, 0], z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z])


def frustum_lines(cams: Cameras, depth: float) -> list[np.ndarray]:
    """Per camera (world-to-camera OpenCV) a polyline (M, 3) in world coordinates: centre -> corners, the
    image rectangle at ``depth``, and a small triangle on the top edge (shows which way is up)."""
    out = []
    for k in range(len(cams)):
        W, H = cams.sizes[k]
        Kinv = np.linalg.inv(cams.K[k])
        uv = np.array([[0, 0], [W, 0], [W, H], [0, H], [W / 2, -0.15 * H]], dtype=np.float64)
        rays = np.concatenate([uv, np.ones((5, 1))], axis=1) @ Kinv.T
        pts_cam = rays / rays[:, 2:] * depth
        pts = (pts_cam - cams.t[k]) @ cams.R[k]  # R^T (p - t), rows
        c = cams.centers[k]
        a, b, cc, d, tip = pts
        out.append(np.stack([c, a, b, c, cc, d, c, a, d, cc, b, tip, a]))
    return out


def frustum_depth(centers: np.ndarray, points: np.ndarray | None, half: float) -> float:
    """Frustum size for the plots: a third of the median camera-to-points distance, at most an eighth of
    the plotted box, and at least a fortieth of it (so tiny rigs stay visible)."""
    if points is not None and len(points):
        target = np.median(points, axis=0)
        d = float(np.median(np.linalg.norm(centers - target, axis=1))) / 3
    else:
        spread = np.linalg.norm(centers - centers.mean(axis=0), axis=1)
        d = float(np.max(spread)) / 3 if len(centers) > 1 else half / 4
    return float(np.clip(d, half / 20, half / 4))


def _viewer_azimuth(R: np.ndarray, D: np.ndarray) -> float:
    """matplotlib azimuth (deg) over the shoulders of cameras ``R`` (world-to-camera OpenCV), 30 degrees
    to the side, in the display axes ``D``."""
    fwd = D @ R[:, 2, :].mean(axis=0)
    if np.hypot(fwd[0], fwd[1]) < 1e-6:
        return -60.0
    return float(np.degrees(np.arctan2(-fwd[1], -fwd[0]))) + 30.0


def _robust_points(points: np.ndarray, colors: np.ndarray, limit: int, seed: int = 0
                   ) -> tuple[np.ndarray, np.ndarray]:
    """At most ``limit`` points and their colours: those inside the 5-95 % box (per axis, padded by 15 %),
    a seeded sample where more remain."""
    if len(points) == 0 or limit <= 0:
        return np.zeros((0, 3)), np.zeros((0, 3), np.uint8)
    lo, hi = np.percentile(points, 5, axis=0), np.percentile(points, 95, axis=0)
    pad = 0.15 * (hi - lo)
    keep = np.all((points >= lo - pad) & (points <= hi + pad), axis=1)
    points, colors = points[keep], colors[keep]
    if len(points) > limit:
        pick = np.random.default_rng(seed).choice(len(points), limit, replace=False)
        points, colors = points[pick], colors[pick]
    return points, colors


def _thumbnail(path: Path, size: int) -> Image.Image:
    with Image.open(path) as img:
        img.draft("RGB", (size, size))  # JPEG: decoded at a fraction of its size, 4-8x faster
        img = ImageOps.exif_transpose(img).convert("RGB")
        img.thumbnail((size, size))
        return img


def _level_counts(marks: Marks, write: np.ndarray) -> dict[str, str]:
    """Legend text per level present: "<label>: <count>", with how many of them were left out."""
    out = {}
    for level, label in marks.labels.items():
        count = sum(v == level for v in marks.levels)
        left = sum(v == level and not w for v, w in zip(marks.levels, write, strict=True))
        if count:
            out[level] = f"{label}: {count}" + (f" ({left} left out)" if left else "")
    return out


def captions(solution: Solution, image_set: ImageSet, write: np.ndarray, marks: Marks
             ) -> list[tuple[str, str]]:
    """Per image the caption of its thumbnail: (index and name, "(left out)" where it was; its evidence,
    reprojection error, camera group and focal)."""
    out = []
    for i, image in enumerate(image_set):
        err = solution.errors[i] * float(np.mean(image.scale))
        detail = f"{err:.2f} px" if np.isfinite(err) else "no points"
        shared = image_set.cameras.count(image.camera) > 1
        camera = f"cam {image.camera + 1}" + (" (shared)" if shared else "")
        if solution.posed[i]:  # the focal in original pixels
            focal = (solution.K[i, 0, 0] + solution.K[i, 1, 1]) / 2 * float(np.mean(image.scale))
            camera += f", f={focal:.0f}px"
        out.append((f"{i}: {image.name}" + ("" if write[i] else " (left out)"),
                    f"{marks.evidence[i]}, {detail}, {camera}"))
    return out


def cameras_png(path: Path, solution: Solution, image_set: ImageSet, cams: Cameras, write: np.ndarray,
                marks: Marks, n_points: int, thumbnail: int) -> None:
    """cameras.png of ``cams`` (world-to-camera OpenCV, the posed images' in original pixels): their 3-D
    frustums coloured by level with at most ``n_points`` points (left), thumbnails (``thumbnail`` px) with
    captions (right); ``write`` marks the images written to the outputs (dashed: left out). Drawn with
    Pillow (``rayinit.drawing``)."""
    levels = marks.levels
    index = np.flatnonzero(solution.posed)
    D = _display_frame(cams.R, cams.centers)
    centers = cams.centers @ D.T
    points, colors = _robust_points(solution.points, solution.colors, n_points)
    p = points @ D.T
    everything = np.concatenate([centers, p]) if len(p) else centers
    half = max(float(np.max(everything.max(axis=0) - everything.min(axis=0))) / 2, 1e-9) * 1.05
    depth = frustum_depth(centers, p if len(p) else None, half)
    frustums = [drawing.Frustum(int(index[k]), line @ D.T, centers[k], marks.colors[levels[index[k]]],
                                bool(write[index[k]])) for k, line in enumerate(frustum_lines(cams, depth))]
    img = drawing.canvas()
    legend = [(marks.colors[v], text) for v, text in _level_counts(marks, write).items()]
    drawing.draw_view(img, frustums, p, colors, _viewer_azimuth(cams.R, D), 22.0, legend)
    n, n_sk, unposed = len(image_set), len(image_set.skipped), len(image_set) - len(index)
    written = int(write.sum())
    drawing.draw_title(img, f"{n} images: {written} written, {len(index) - written} left out"
                       + (f", {unposed} without pose" if unposed else "") + f"; {len(solution.points)} points"
                       + (f"; {n_sk} skipped" if n_sk else ""))
    cells = drawing.layout(captions(solution, image_set, write, marks))
    thumbs = [_thumbnail(image.work, thumbnail) for image in image_set]
    drawing.draw_thumbnails(img, thumbs, cells, [marks.colors[v] if v else NO_POSE for v in levels],
                            [bool(w) for w in write])
    drawing.save_png(img, path)


def cameras_html(path: Path, solution: Solution, image_set: ImageSet, cams: Cameras, write: np.ndarray,
                 marks: Marks, n_points: int) -> None:
    """cameras.html of ``cams`` (world-to-camera OpenCV, the posed images' in original pixels), the scene
    of cameras.png with at most ``n_points`` points, interactive (plotly, JavaScript embedded: opens
    offline); one legend entry per level (click to hide), hover: source, evidence, error, written or left
    out."""
    levels = marks.levels
    index = np.flatnonzero(solution.posed)
    D = _display_frame(cams.R, cams.centers)
    traces = []  # the plotly figure as plain dicts (``_write_plotly_html``)
    points, colors = _robust_points(solution.points, solution.colors, n_points)
    everything = np.concatenate([cams.centers, points]) @ D.T
    half = max(float(np.max(everything.max(axis=0) - everything.min(axis=0))) / 2, 1e-9)
    depth = frustum_depth(cams.centers @ D.T, points @ D.T if len(points) else None, half)
    if len(points):
        p = points @ D.T
        traces.append({"type": "scatter3d", "x": p[:, 0], "y": p[:, 1], "z": p[:, 2], "mode": "markers",
                       "name": "points", "hoverinfo": "skip",
                       "marker": {"size": 1.5, "color": [f"rgb({r},{g},{b})" for r, g, b in colors]}})
    lines = frustum_lines(cams, depth)
    for level, label in _level_counts(marks, write).items():
        ks = [k for k in range(len(index)) if levels[index[k]] == level]
        xyz = []
        for k in ks:
            xyz.append(lines[k] @ D.T)
            xyz.append(np.full((1, 3), np.nan))
        q = np.concatenate(xyz)
        color = marks.colors[level]
        traces.append({"type": "scatter3d", "x": q[:, 0], "y": q[:, 1], "z": q[:, 2], "mode": "lines",
                       "name": label, "legendgroup": level, "line": {"color": color, "width": 4},
                       "hoverinfo": "skip"})
        c = cams.centers[ks] @ D.T
        text = []
        for k in ks:
            i = index[k]
            err = solution.errors[i] * float(np.mean(image_set[i].scale))
            text.append(f"{i}: {image_set[i].name}<br>{marks.labels[level]}: "
                        f"{marks.evidence[i]}<br>source {SOURCE_LABELS[solution.sources[i]]}, "
                        + (f"{err:.2f} px, {solution.observations[i]} observations" if np.isfinite(err)
                           else "no points") + ("" if write[i] else "<br>left out of the outputs"))
        traces.append({"type": "scatter3d", "x": c[:, 0], "y": c[:, 1], "z": c[:, 2], "mode": "markers+text",
                       "legendgroup": level, "text": [str(index[k]) for k in ks], "hovertext": text,
                       "hoverinfo": "text", "marker": {"size": 4, "color": color}, "showlegend": False})
    layout = {"title": {"text": f"rayinit: {len(index)} of {len(image_set)} images posed, {int(write.sum())} "
                                f"written; {len(solution.points)} points"},
              "scene": {"aspectmode": "data", "xaxis": {"visible": False}, "yaxis": {"visible": False},
                        "zaxis": {"visible": False}},
              "margin": {"l": 0, "r": 0, "t": 40, "b": 0},
              "legend": {"itemsizing": "constant", "title": {"text": "confidence"}}}
    _write_plotly_html(path, traces, layout)


def _write_plotly_html(path: Path, traces: list[dict], layout: dict) -> None:
    """A standalone page drawing the plotly figure (plain dicts, arrays allowed; NaN: a gap), with
    plotly.js from the installed plotly package embedded, so that it opens offline. Written directly:
    plotly's Python side (import, validation) costs a run more than the page itself."""
    spec = importlib.util.find_spec("plotly")
    js = Path(spec.submodule_search_locations[0], "package_data", "plotly.min.js") if spec else None
    if js is None or not js.is_file():
        raise FileNotFoundError("plotly.min.js of the plotly package is missing: pip install plotly")

    def plain(value: Any) -> Any:
        value = value.tolist() if isinstance(value, np.ndarray) else value
        if isinstance(value, float) and not np.isfinite(value):
            return None
        if isinstance(value, dict):
            return {k: plain(v) for k, v in value.items()}
        return [plain(v) for v in value] if isinstance(value, list | tuple) else value

    figure = json.dumps({"data": plain(traces), "layout": plain(layout)}, separators=(",", ":"),
                        allow_nan=False).replace("</", "<\\/")
    path.write_text(
        '<!DOCTYPE html>\n<html><head><meta charset="utf-8"><title>rayinit cameras</title>\n<script>'
        + js.read_text(encoding="utf-8") + '</script></head>\n<body style="margin:0">'
        '<div id="cameras" style="width:100vw;height:100vh"></div>\n<script>const figure = ' + figure
        + ';\nPlotly.newPlot("cameras", figure.data, figure.layout, {responsive: true});</script>'
        '</body></html>\n', encoding="utf-8")
