"""Stage 5: each pose's confidence level and which poses ``--unsupported`` writes (``confidence``, this
stage's helper, run first), then the outputs, written atomically: a temporary folder beside OUT_DIR,
moved into place at the end; report.json is the records of the recipe and the stages before with this
stage's own.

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
- ``cameras.png`` (Pillow) and ``cameras.html`` (plotly.js embedded, works offline; ``rayinit.plots``):
  camera frustums of every posed image coloured by confidence (legend: count per level, how many
  were left out), the points, and the input thumbnails.

The points (``points3D.ply``, ``sparse/0``) are those seen by at least two written images.

Poses everywhere are in one world: the SfM model's where SfM registered images, else the prediction's
normalised world (camera 0 at the origin looking down +z, |t_0| = 1). Intrinsics are in pixels of the
upright original images: K_original = diag(sx, sy, 1) K_processing (``InputImage.scale``).
"""

from __future__ import annotations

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

from rayinit import plots
from rayinit.image_set import ImageSet, plain_8bit, to_rgb
from rayinit.io import atomic_output, check_writable, write_transforms
from rayinit.io.colmap import cameras_to_reconstruction, colmap_camera, write_checked
from rayinit.io.nerfstudio import json_default
from rayinit.record import Record
from rayinit.scene import Cameras, Scene
from rayinit.solution import Solution
from rayinit.stages.export import confidence

log = logging.getLogger("rayinit")

# unsupported: the ``--unsupported`` policy (``confidence.POLICIES``); overwrite: replace an existing
# OUT_DIR; text: also the COLMAP model as text
_BASE = {"unsupported": "drop", "overwrite": False, "text": False, "jpeg_quality": 95}
confs = {
    "default": {**_BASE, "pictures": True, "png_points": 6000, "html_points": 30000, "thumbnail": 256},
    "minimal": {**_BASE, "pictures": False, "png_points": 0, "html_points": 0, "thumbnail": 0},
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
# pictures (drawn by rayinit.plots)


def marks(levels: list[confidence.Confidence | None]) -> plots.Marks:
    """What cameras.png and cameras.html say of each image (``levels``: its ``confidence.assess``): its
    level, its evidence in words (``confidence.describe``), the levels' labels and colours in their order."""
    return plots.Marks([c.level if c else None for c in levels], [confidence.describe(c) for c in levels],
                       {v: confidence.LABELS[v] for v in confidence.LEVELS},
                       {v: confidence.COLORS[v] for v in confidence.LEVELS})


# ----------------------------------------------------------------------------------------------------
# the stage


def main(conf: dict, solution: Solution, image_set: ImageSet, records: Record, out_dir: str | os.PathLike
         ) -> dict:
    """Every output of the module docstring into ``out_dir`` (atomically; never over an existing folder
    without ``conf["overwrite"]``): the poses ``confidence.main`` lets through under
    ``conf["unsupported"]`` go into images/, transforms.json and sparse/0. ``records``: the run's so far
    (mode, options, the stages' entries and timings, ...; not changed); report.json is them, "timings"
    with this stage's, then its per-image records, outcome and point count. Returns report.json's dict."""
    conf = {**confs["default"], **conf}
    t_start = time.perf_counter()
    levels, write = confidence.main(conf["unsupported"], solution, image_set.names)
    log.info("[export] writing %s ...", out_dir)
    out_dir = check_writable(out_dir, conf["overwrite"])
    index = np.flatnonzero(write)  # posed images only: an unposed one has no confidence level
    if len(index) == 0:
        raise ValueError("no image has a pose: nothing to write")
    with atomic_output(out_dir, overwrite=conf["overwrite"]) as tmp:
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
        if conf["text"]:
            write_checked(rec, model_dir, text=True)
        if conf["pictures"]:
            shown = marks(levels)
            posed = original_cameras(solution, image_set, np.flatnonzero(solution.posed))
            plots.cameras_png(tmp / "cameras.png", solution, image_set, posed, write, shown,
                              conf["png_points"], conf["thumbnail"])
            plots.cameras_html(tmp / "cameras.html", solution, image_set, posed, write, shown,
                               conf["html_points"])
        result = confidence.outcome(levels, write)
        notes = [confidence.NO_SUPPORT_WARNING] if result["no_pose_supported"] else []
        seconds = time.perf_counter() - t_start
        report = {**records.report, "timings": {**records.timings, "export": seconds},
                  "images": image_records(solution, image_set, write, levels),
                  "cameras": camera_groups(image_set, write),
                  "outcome": result, "skipped": image_set.skipped,
                  "warnings": [*image_set.warnings, *records.report.get("warnings", []), *notes],
                  "points": len(ids),
                  "convention": "R, t world-to-camera (x_cam = R x_world + t), OpenCV camera axes (x right, "
                                "y down, z forward); K in pixels of the upright original image, top-left "
                                "pixel centre (0.5, 0.5); reprojection errors in original pixels"}
        (tmp / "report.json").write_text(json.dumps(report, indent=1, default=json_default) + "\n")
    return report
