"""Stage 5: each pose's confidence level (``confidence``, this stage's helper, which the recipe runs first)
and the outputs, written atomically: a temporary folder beside OUT_DIR, moved into place at the end.

OUT_DIR holds

- ``images/``: copies of the written input images (posed; with ``write``, those it selects), upright
  and 8-bit RGB, L or RGBA, as nerfstudio and gsplat read them (files without EXIF rotation in those
  modes byte for byte; rotated ones re-encoded without the tag, other modes (CMYK, palette, 16-bit,
  LA) converted to RGB as the processing copies; JPEG quality 95, 4:4:4), at their original resolution.
  transforms.json and the COLMAP model refer to these, so OUT_DIR is a self-contained nerfstudio /
  COLMAP workspace that can be moved or shared, tools that ignore EXIF see the pixels the poses
  describe, and nothing done to OUT_DIR can touch the photos (copies, not links: sparse sets are small).
- ``transforms.json``: nerfstudio (camera-to-world, OpenGL axes), ``file_path`` "images/<name>",
  intrinsics at the top level where every written image shares one camera, per frame where they differ,
  ``ply_file_path`` "points3D.ply" where there are points, an
  identity ``applied_transform`` (3 x 4: the poses are in rayinit's world, not re-oriented as
  ``ns-process-data`` does) and instant-ngp's region keys (``ngp_region``): ``aabb`` (the box to model)
  and ``aabb_scale`` (a power of two, the region around it that holds the cameras).
- ``sparse/0/``: COLMAP binary model (``--text``: also the .txt files), one camera per camera group, all
  keypoints of the processing copies scaled to the original pixels, tracks of the final points.
- ``points3D.ply``: the sparse points with colours (only written when there are points).
- ``report.json``: per image (every one, written or not) name, source, ``confidence`` (level and its
  numbers, ``rayinit.stages.export.confidence``), ``written``, pose, intrinsics, ``camera`` (its camera group)
  and ``focal_prior`` (where its camera's focal started from), reprojection error (original pixels),
  observations; ``cameras``: which images share a camera; ``outcome`` (``confidence.outcome``: poses
  posed, supported and written, ``no_pose_supported`` and the ``exit_code`` that says it, with a line in
  ``warnings``); stage timings; versions; what was skipped and why.
- ``cameras.png`` (Pillow) and ``cameras.html`` (plotly.js embedded, works offline):
  camera frustums of every posed image coloured by confidence (legend: count per level, how many
  were left out), the points, and the input thumbnails.

The points (``points3D.ply``, ``sparse/0``) are those seen by at least two written images.

Poses everywhere are in one world: the SfM model's where SfM registered images, else the prediction's
normalised world (camera 0 at the origin looking down +z, |t_0| = 1). Intrinsics are in pixels of the
upright original images: K_original = diag(sx, sy, 1) K_processing (``InputImage.scale``).
"""

from __future__ import annotations

import importlib.util
import json
import logging
import os
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap
from PIL import Image, ImageOps

from rayinit import drawing
from rayinit.image_set import ImageSet, plain_8bit, to_rgb
from rayinit.io import atomic_output, check_writable, write_transforms
from rayinit.io.colmap import cameras_to_reconstruction, colmap_camera, write_checked
from rayinit.io.nerfstudio import json_default
from rayinit.scene import Cameras, Scene
from rayinit.solution import Solution
from rayinit.stages.export import confidence

log = logging.getLogger("rayinit")

SOURCE_LABELS = {"sfm": "SfM", "rays+ba": "rays + BA", "rays": "rays", "none": "no pose"}

confs = {
    "default": {"pictures": True, "png_points": 6000, "html_points": 30000, "thumbnail": 256,
                "jpeg_quality": 95},
    "minimal": {"pictures": False, "png_points": 0, "html_points": 0, "thumbnail": 0, "jpeg_quality": 95},
}


# ----------------------------------------------------------------------------------------------------
# cameras in original pixels


def original_cameras(solution: Solution, image_set: ImageSet, index: np.ndarray) -> Cameras:
    """The cameras ``index`` of the solution (world-to-camera OpenCV) with K in pixels of the upright
    original images."""
    K = solution.K[index].copy()
    scale = np.stack([image_set[i].scale for i in index])
    K[:, 0, :] *= scale[:, :1]
    K[:, 1, :] *= scale[:, 1:]
    sizes = np.array([image_set[i].size for i in index])
    return Cameras(solution.R[index], solution.t[index], K, sizes, solution.dist[index])


def _save_upright(src: Path, dst: Path, quality: int) -> None:
    """Re-encode ``src`` upright (EXIF orientation applied, tag dropped) as 8-bit RGB / L / RGBA in its own
    format (other modes converted as the processing copies: ``rayinit.image_set.to_rgb``)."""
    with Image.open(src) as img:
        out = ImageOps.exif_transpose(img)
        if not plain_8bit(src):
            out = to_rgb(out)
        fmt = img.format or "PNG"
        kwargs: dict[str, Any] = {"quality": quality, "subsampling": 0} if fmt == "JPEG" else {}
        exif = out.getexif()
        exif.pop(0x0112, None)
        out.save(dst, format=fmt, exif=exif.tobytes(), **kwargs)


def copy_images(image_set: ImageSet, index: np.ndarray, dest: Path, quality: int = 95) -> list[Path]:
    """Upright 8-bit copies of the images ``index`` in ``dest`` (byte-for-byte where nothing changes)."""
    dest.mkdir(parents=True, exist_ok=True)
    out = []
    for i in index:
        image = image_set[i]
        target = dest / image.name
        if image.rotated or not plain_8bit(image.source):
            _save_upright(image.source, target, quality)
        else:
            shutil.copyfile(image.source, target)
        out.append(target)
    return out


def colmap_model(solution: Solution, image_set: ImageSet, index: np.ndarray) -> pycolmap.Reconstruction:
    """A pycolmap model in original pixels (world-to-camera OpenCV): one image per posed image (ids 1..),
    one camera per distinct intrinsics (a camera group shares one K: one camera), the keypoints of the
    solution's model scaled to the original pixels, its points and tracks (those still seen by >= 2
    exported images)."""
    src = solution.reconstruction
    src_images = {im.name: im for im in src.images.values()} if src is not None else {}
    keypoints, new_ids = [], {}
    for k, i in enumerate(index):
        image = image_set[i]
        old = src_images.get(image.work_name)
        xy = np.zeros((0, 2))
        if old is not None:
            xy = np.array([p.xy for p in old.points2D], dtype=np.float64).reshape(-1, 2) * image.scale
            new_ids[old.image_id] = k + 1
        keypoints.append(xy)
    rec = cameras_to_reconstruction([image_set[i].name for i in index],
                                    original_cameras(solution, image_set, index), keypoints, model="PINHOLE",
                                    shared=True)
    if src is not None:
        for pid in sorted(src.point3D_ids()):
            point = src.points3D[pid]
            elements = [pycolmap.TrackElement(new_ids[el.image_id], el.point2D_idx)
                        for el in point.track.elements if el.image_id in new_ids]
            if len(elements) >= 2:
                rec.add_point3D(point.xyz, pycolmap.Track(elements), point.color)
    return rec


# the part of the sparse points inside the instant-ngp box (percentiles per axis), instant-ngp's largest
# aabb_scale, and the box side where the cameras alone span nothing (one camera, no points)
NGP = {"percentiles": (2.0, 98.0), "max_aabb_scale": 128, "unit": 1.0}


def ngp_region(points: np.ndarray | None, centers: np.ndarray) -> dict:
    """instant-ngp's ``aabb`` [[min x, y, z], [max x, y, z]] (world units) and ``aabb_scale`` for the
    written cameras (``centers`` (N, 3)) and sparse points: the box is the 2-98 % percentile box of the
    points (robust to stray points), or that of the camera centres where there are no points; instant-ngp
    maps the box's longest side onto its unit cube, and ``aabb_scale`` is the smallest power of two
    (1..128) whose cube around the box's centre holds every camera."""
    if points is not None and len(points):
        lo, hi = np.percentile(points, NGP["percentiles"], axis=0)
    else:
        lo, hi = centers.min(axis=0), centers.max(axis=0)
    side = float(np.max(hi - lo))
    if side <= 0:
        lo, hi, side = lo - NGP["unit"] / 2, hi + NGP["unit"] / 2, NGP["unit"]
    reach = float(np.max(np.abs(centers - (lo + hi) / 2))) * 2 / side  # cube side (box units) for cameras
    scale = 1
    while scale < reach and scale < NGP["max_aabb_scale"]:
        scale *= 2
    return {"aabb": [lo.tolist(), hi.tolist()], "aabb_scale": scale}


IDENTITY_3X4 = np.eye(4)[:3].tolist()


# ----------------------------------------------------------------------------------------------------
# report


def focal_prior(image) -> dict:
    """The focal prior an image's camera started from: "source" ("exif" / "default"), the focal in pixels
    of the original, the EXIF 35 mm value used, and why a focal tag of the file was not used."""
    out = {"source": image.focal_prior, "focal_px": float(image.prior_focal * np.mean(image.scale))}
    if image.focal_35mm:
        out["exif_35mm"] = image.focal_35mm
    if image.exif_note:
        out["exif_ignored"] = image.exif_note
    return out


def camera_groups(image_set: ImageSet, write: np.ndarray) -> list[dict]:
    """One record per camera group (``InputImage.camera``): its number (1, 2, ...; report.json's per-image
    "camera"), its images, and which of them are written."""
    groups: dict[int, list[int]] = {}
    for i, image in enumerate(image_set):
        groups.setdefault(image.camera, []).append(i)
    return [{"camera": g + 1, "images": [image_set[i].name for i in members],
             "written": [image_set[i].name for i in members if write[i]]}
            for g, members in sorted(groups.items())]


def image_records(solution: Solution, image_set: ImageSet, write: np.ndarray,
                  levels: list[confidence.Confidence | None]) -> list[dict]:
    """One report entry per image (posed or not): source, confidence (``levels``, None unposed), whether
    it was ``written`` (bool mask), pose world-to-camera OpenCV, K in original pixels; where SfM ran with
    checks, "sfm": the strategy that posed it and each candidate's checks and evidence."""
    refine = solution.info.get("refine", {}).get("images", {})
    intrinsics = solution.info.get("merge", {}).get("intrinsics", {})
    checks = solution.info.get("sfm_checks", {})
    records = []
    for i, image in enumerate(image_set):
        rec: dict[str, Any] = {"name": image.name, "source": solution.sources[i],
                               "confidence": levels[i].record() if levels[i] else None,
                               "written": bool(write[i]), "width": image.size[0], "height": image.size[1],
                               "camera": image.camera + 1, "focal_prior": focal_prior(image)}
        if solution.posed[i]:
            cam = original_cameras(solution, image_set, np.array([i]))
            scale = float(np.mean(image.scale))
            err = solution.errors[i]
            rec.update({
                "R": cam.R[0].tolist(), "t": cam.t[0].tolist(), "center": cam.centers[0].tolist(),
                "K": cam.K[0].tolist(), "distortion": cam.dist[0].tolist(),
                "camera_model": colmap_camera(cam.K[0], cam.dist[0], image.size, 1).model.name,
                "reprojection_error_px": None if not np.isfinite(err) else float(err * scale),
                "observations": int(solution.observations[i]),
            })
            if image.name in intrinsics:
                rec["intrinsics_from"] = intrinsics[image.name]
            if image.name in refine:
                rec["refinement"] = refine[image.name]
        if image.name in checks:
            rec["sfm"] = checks[image.name]
        if image.rotated:
            rec["exif_orientation"] = image.orientation
        if tuple(image.work_size) != tuple(image.size):
            rec["processed_at"] = list(image.work_size)
        records.append(rec)
    return records


# ----------------------------------------------------------------------------------------------------
# pictures


def _display_frame(R: np.ndarray, centers: np.ndarray) -> np.ndarray:
    """A rotation (3, 3) taking world to display axes: the cameras' mean up direction (-y of OpenCV
    cameras) becomes +z, so rigs look upright in the plots."""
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
    """Per camera a polyline (M, 3) in world coordinates: centre -> corners, the image rectangle at
    ``depth``, and a small triangle on the top edge (shows which way is up)."""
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
    """matplotlib azimuth (deg) that looks over the cameras' shoulders, 30 degrees to the side."""
    fwd = D @ R[:, 2, :].mean(axis=0)
    if np.hypot(fwd[0], fwd[1]) < 1e-6:
        return -60.0
    return float(np.degrees(np.arctan2(-fwd[1], -fwd[0]))) + 30.0


def _robust_points(points: np.ndarray, colors: np.ndarray, centers: np.ndarray, limit: int,
                   seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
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


NO_POSE = "#7f7f7f"


def _level_counts(levels: list[str | None], write: np.ndarray) -> dict[str, str]:
    """Legend text per level present: "<label>: <count>", with how many of them were left out."""
    out = {}
    for level in confidence.LEVELS:
        count = sum(v == level for v in levels)
        left = sum(v == level and not w for v, w in zip(levels, write, strict=True))
        if count:
            out[level] = f"{confidence.LABELS[level]}: {count}" + (f" ({left} left out)" if left else "")
    return out


def captions(solution: Solution, image_set: ImageSet, write: np.ndarray,
             conf_all: list[confidence.Confidence | None]) -> list[tuple[str, str]]:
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
                    f"{confidence.describe(conf_all[i])}, {detail}, {camera}"))
    return out


def plot_png(path: Path, solution: Solution, image_set: ImageSet, conf: dict, write: np.ndarray,
             conf_all: list[confidence.Confidence | None]) -> None:
    """cameras.png: 3-D frustums of the posed images coloured by confidence with the points (left),
    thumbnails with captions (right); ``write`` marks the images written to the outputs (dashed: left
    out; ``conf_all`` each image's ``confidence.assess``). Drawn with Pillow (``rayinit.drawing``)."""
    levels = [c.level if c else None for c in conf_all]
    index = np.flatnonzero(solution.posed)
    cams = original_cameras(solution, image_set, index)
    D = _display_frame(cams.R, cams.centers)
    centers = cams.centers @ D.T
    points, colors = _robust_points(solution.points, solution.colors, solution.centers, conf["png_points"])
    p = points @ D.T
    everything = np.concatenate([centers, p]) if len(p) else centers
    half = max(float(np.max(everything.max(axis=0) - everything.min(axis=0))) / 2, 1e-9) * 1.05
    depth = frustum_depth(centers, p if len(p) else None, half)
    frustums = [drawing.Frustum(int(index[k]), line @ D.T, centers[k], confidence.COLORS[levels[index[k]]],
                                bool(write[index[k]])) for k, line in enumerate(frustum_lines(cams, depth))]
    img = drawing.canvas()
    legend = [(confidence.COLORS[v], text) for v, text in _level_counts(levels, write).items()]
    drawing.draw_view(img, frustums, p, colors, _viewer_azimuth(cams.R, D), 22.0, legend)
    n, n_sk, unposed = len(image_set), len(image_set.skipped), len(image_set) - len(index)
    written = int(write.sum())
    drawing.draw_title(img, f"{n} images: {written} written, {len(index) - written} left out"
                       + (f", {unposed} without pose" if unposed else "") + f"; {len(solution.points)} points"
                       + (f"; {n_sk} skipped" if n_sk else ""))
    cells = drawing.layout(captions(solution, image_set, write, conf_all))
    thumbs = [_thumbnail(image.work, conf["thumbnail"]) for image in image_set]
    drawing.draw_thumbnails(img, thumbs, cells, [confidence.COLORS[v] if v else NO_POSE for v in levels],
                            [bool(w) for w in write])
    drawing.save_png(img, path)


def plot_html(path: Path, solution: Solution, image_set: ImageSet, conf: dict, write: np.ndarray,
              conf_all: list[confidence.Confidence | None]) -> None:
    """cameras.html: the same scene, interactive (plotly, JavaScript embedded: opens offline); one legend
    entry per confidence level (click to hide), hover: source, evidence, error, written or left out."""
    levels = [c.level if c else None for c in conf_all]
    index = np.flatnonzero(solution.posed)
    cams = original_cameras(solution, image_set, index)
    D = _display_frame(cams.R, cams.centers)
    traces = []  # the plotly figure as plain dicts (``_write_plotly_html``)
    points, colors = _robust_points(solution.points, solution.colors, solution.centers, conf["html_points"])
    everything = np.concatenate([cams.centers, points]) @ D.T
    half = max(float(np.max(everything.max(axis=0) - everything.min(axis=0))) / 2, 1e-9)
    depth = frustum_depth(cams.centers @ D.T, points @ D.T if len(points) else None, half)
    if len(points):
        p = points @ D.T
        traces.append({"type": "scatter3d", "x": p[:, 0], "y": p[:, 1], "z": p[:, 2], "mode": "markers",
                       "name": "points", "hoverinfo": "skip",
                       "marker": {"size": 1.5, "color": [f"rgb({r},{g},{b})" for r, g, b in colors]}})
    lines = frustum_lines(cams, depth)
    for level, label in _level_counts(levels, write).items():
        ks = [k for k in range(len(index)) if levels[index[k]] == level]
        xyz = []
        for k in ks:
            xyz.append(lines[k] @ D.T)
            xyz.append(np.full((1, 3), np.nan))
        q = np.concatenate(xyz)
        color = confidence.COLORS[level]
        traces.append({"type": "scatter3d", "x": q[:, 0], "y": q[:, 1], "z": q[:, 2], "mode": "lines",
                       "name": label, "legendgroup": level, "line": {"color": color, "width": 4},
                       "hoverinfo": "skip"})
        c = cams.centers[ks] @ D.T
        text = []
        for k in ks:
            i = index[k]
            err = solution.errors[i] * float(np.mean(image_set[i].scale))
            text.append(f"{i}: {image_set[i].name}<br>{confidence.LABELS[level]}: "
                        f"{confidence.describe(conf_all[i])}<br>source {SOURCE_LABELS[solution.sources[i]]}, "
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


# ----------------------------------------------------------------------------------------------------
# the stage


def main(conf: dict, solution: Solution, image_set: ImageSet, out_dir: str | os.PathLike,
         report: dict | None = None, overwrite: bool = False, text: bool = False,
         write: np.ndarray | None = None, levels: list[confidence.Confidence | None] | None = None) -> Path:
    """Write every output of the module docstring into ``out_dir`` (atomically; never over an existing
    folder without ``overwrite``). ``write`` (bool per image; default every posed one): the images that go
    into images/, transforms.json and sparse/0; ``levels`` each image's ``confidence.assess`` (None:
    assessed here). ``report`` (run-level facts: mode, timings, the stages' ``warnings``, ...) goes into
    report.json, and gets its per-image records, outcome and point count added, as written."""
    conf = {**confs["default"], **conf}
    t_start = time.perf_counter()
    out_dir = check_writable(out_dir, overwrite)
    write = solution.posed if write is None else np.asarray(write, dtype=bool) & solution.posed
    index = np.flatnonzero(write)
    if len(index) == 0:
        raise ValueError("no image has a pose: nothing to write")
    report = {} if report is None else report
    levels = confidence.assess(solution, image_set.names) if levels is None else levels
    with atomic_output(out_dir, overwrite=overwrite) as tmp:
        tmp.mkdir()
        paths = copy_images(image_set, index, tmp / "images", conf["jpeg_quality"])
        cams = original_cameras(solution, image_set, index)
        rec = colmap_model(solution, image_set, index)
        rec.update_point_3d_errors()
        ids = sorted(rec.point3D_ids())
        points = np.array([rec.points3D[i].xyz for i in ids]).reshape(-1, 3) if ids else None
        colors = np.array([rec.points3D[i].color for i in ids], np.uint8).reshape(-1, 3) if ids else None
        write_transforms(Scene(cams, paths, points=points, colors=colors), tmp / "transforms.json",
                         ply_path=tmp / "points3D.ply",
                         extra={"applied_transform": IDENTITY_3X4, **ngp_region(points, cams.centers)})
        model_dir = tmp / "sparse" / "0"
        model_dir.mkdir(parents=True)
        write_checked(rec, model_dir)  # read back: pycolmap does not check its writes (a full disk)
        if text:
            write_checked(rec, model_dir, text=True)
        if conf["pictures"]:
            plot_png(tmp / "cameras.png", solution, image_set, conf, write, levels)
            plot_html(tmp / "cameras.html", solution, image_set, conf, write, levels)
        result = confidence.outcome(levels, write)
        notes = [confidence.NO_SUPPORT_WARNING] if result["no_pose_supported"] else []
        report.update({"images": image_records(solution, image_set, write, levels),
                       "cameras": camera_groups(image_set, write),
                       "outcome": result, "skipped": image_set.skipped,
                       "warnings": [*image_set.warnings, *report.get("warnings", []), *notes],
                       "points": len(ids),
                       "convention": "R, t world-to-camera (x_cam = R x_world + t), OpenCV camera axes (x "
                                     "right, y down, z forward); K in pixels of the upright original image, "
                                     "top-left pixel centre (0.5, 0.5); reprojection errors in original "
                                     "pixels"})
        report.setdefault("timings", {})["export"] = time.perf_counter() - t_start
        (tmp / "report.json").write_text(json.dumps(report, indent=1, default=json_default) + "\n")
    return out_dir
