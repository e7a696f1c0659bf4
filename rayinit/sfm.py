"""Stage 2: structure from motion with pycolmap: SIFT features, exhaustive matching, incremental mapping.

CPU only, ``num_threads`` threads (2 on the target machine), pycolmap logging quiet (errors only).
One camera per image (COLMAP's default camera mode: photos may differ in size and zoom), model
``SIMPLE_RADIAL``, focal prior from the EXIF 35 mm equivalent of the input file where it has one
(also for rotated / downscaled processing copies), else COLMAP's 1.2 x the longer side. The largest
model is kept; ``SfMResult.complete`` tells whether it holds every image.

Trust rule: an image the mapper registered while seeing fewer than ``min_observations`` 3-D points is
treated as unregistered (COLMAP can register from two-view geometry alone, or from a degenerate
initial pair whose points were all filtered, e.g. a static background behind a turntable); with
fewer than two trusted images the model counts as failed. Structure-less registration is off.
"""

from __future__ import annotations

import logging
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pycolmap

from rayinit.align import NONE, Solution, set_points, solution_from_reconstruction
from rayinit.images import ImageSet

log = logging.getLogger("rayinit")

_MAPPER = {"min_model_size": 2, "init_min_num_inliers": 100, "abs_pose_min_num_inliers": 30,
           "structure_less_registration_fallback": False}
confs = {
    # min_observations: a registered image seeing fewer 3-D points is not trusted (treated as unregistered)
    "default": {"max_num_features": 8192, "camera_model": "SIMPLE_RADIAL", "single_camera": False,
                "num_threads": 2, "seed": 0, "min_observations": 30, "mapper": dict(_MAPPER)},
    "fast": {"max_num_features": 4096, "camera_model": "SIMPLE_RADIAL", "single_camera": False,
             "num_threads": 2, "seed": 0, "min_observations": 30, "mapper": dict(_MAPPER)},
}


def quiet_logs(level: int = 3) -> None:
    """pycolmap's log (glog) goes to stderr only, never to log files in the temp folder, from ``level``
    on: 3 (default) fatal errors only (failures reach rayinit as exceptions or empty results; COLMAP's
    ERROR lines such as "Failed to create any sparse model" are expected outcomes here), 0 everything."""
    pycolmap.logging.logtostderr = True
    pycolmap.logging.minloglevel = level
    pycolmap.logging.stderrthreshold = max(level, 2)


@dataclass
class SfMResult:
    """The database (features + verified matches), the largest model (None if SfM failed), and its
    solution (poses of the registered images, source "sfm")."""

    database: Path
    reconstruction: pycolmap.Reconstruction | None
    solution: Solution
    n_models: int = 0
    timings: dict = field(default_factory=dict)

    @property
    def n_registered(self) -> int:
        return int(self.solution.posed.sum())

    @property
    def complete(self) -> bool:
        return bool(self.solution.posed.all())


def extract_features(conf: dict, image_set: ImageSet, database: str | os.PathLike) -> None:
    """SIFT features of the processing copies into ``database`` (created), one camera per image."""
    conf = {**confs["default"], **conf}
    options = pycolmap.FeatureExtractionOptions()
    options.num_threads = conf["num_threads"]
    options.sift.max_num_features = conf["max_num_features"]
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = conf["camera_model"]
    mode = pycolmap.CameraMode.SINGLE if conf["single_camera"] else pycolmap.CameraMode.AUTO
    pycolmap.extract_features(database, image_set.work_dir, image_names=image_set.work_names,
                              camera_mode=mode, reader_options=reader, extraction_options=options,
                              device=pycolmap.Device.cpu)
    set_exif_focals(database, image_set)


def set_exif_focals(database: str | os.PathLike, image_set: ImageSet) -> None:
    """Give each database camera the EXIF focal of its image (processing copies lose EXIF), as a prior."""
    db = pycolmap.Database.open(str(database))
    try:
        for im in db.read_all_images():
            if im.name not in image_set.work_names:
                continue
            focal = image_set[image_set.index(im.name)].exif_focal
            camera = db.read_camera(im.camera_id)
            if focal is None or camera.has_prior_focal_length:
                continue
            params = np.array(camera.params, dtype=np.float64)
            params[list(camera.focal_length_idxs())] = focal
            camera.params = params
            camera.has_prior_focal_length = True
            db.update_camera(camera)
    finally:
        db.close()


def match_features(conf: dict, database: str | os.PathLike) -> None:
    """Exhaustive SIFT matching with geometric verification (two-view geometries) in ``database``."""
    conf = {**confs["default"], **conf}
    options = pycolmap.FeatureMatchingOptions()
    options.num_threads = conf["num_threads"]
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = conf["seed"]
    pycolmap.match_exhaustive(database, matching_options=options, verification_options=verification,
                              device=pycolmap.Device.cpu)


def reconstruct(conf: dict, image_set: ImageSet, database: str | os.PathLike,
                output: str | os.PathLike) -> tuple[pycolmap.Reconstruction | None, int]:
    """Incremental mapping -> (the model with the most registered images or None, number of models)."""
    conf = {**confs["default"], **conf}
    output = Path(output)
    shutil.rmtree(output, ignore_errors=True)
    output.mkdir(parents=True)
    options = pycolmap.IncrementalPipelineOptions()
    options.num_threads = conf["num_threads"]
    options.random_seed = conf["seed"]
    for key, value in conf["mapper"].items():
        if hasattr(options, key):
            setattr(options, key, value)
        else:
            setattr(options.mapper, key, value)
    pycolmap.set_random_seed(conf["seed"])
    models = pycolmap.incremental_mapping(database, image_set.work_dir, output, options)
    if not models:
        return None, 0
    best = max(models.values(), key=lambda r: r.num_reg_images())
    return (best if best.num_reg_images() >= 2 else None), len(models)


def main(conf: dict, image_set: ImageSet, work_dir: str | os.PathLike, mapping: bool = True) -> SfMResult:
    """Features, matches and (with ``mapping``) incremental SfM of ``image_set`` in ``work_dir``."""
    conf = {**confs["default"], **conf}
    quiet_logs()
    work_dir = Path(work_dir)
    work_dir.mkdir(parents=True, exist_ok=True)
    database = work_dir / "database.db"
    database.unlink(missing_ok=True)
    timings = {}
    t0 = time.perf_counter()
    extract_features(conf, image_set, database)
    timings["features"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    match_features(conf, database)
    timings["matching"] = time.perf_counter() - t0
    rec, n_models = None, 0
    if mapping:
        t0 = time.perf_counter()
        rec, n_models = reconstruct(conf, image_set, database, work_dir / "sfm")
        timings["mapping"] = time.perf_counter() - t0
    sol = solution_from_reconstruction(rec, image_set) if rec is not None else Solution.empty(len(image_set))
    weak = [i for i in np.flatnonzero(sol.posed) if sol.observations[i] < conf["min_observations"]]
    for i in weak:
        log.warning("SfM registered %s seeing only %d points (< %d): not trusted", image_set[i].name,
                    sol.observations[i], conf["min_observations"])
        sol.sources[i] = NONE
    if 0 < sol.posed.sum() < 2:
        sol.sources = [NONE] * len(sol.sources)
    if not sol.posed.any():
        rec, sol = None, Solution.empty(len(image_set))
    elif weak:
        for image in rec.images.values():
            if image.has_pose and image.name in {image_set[i].work_name for i in weak}:
                rec.deregister_frame(image.frame_id)
        set_points(sol, rec, image_set)
    sol.info["sfm_untrusted"] = [image_set[i].name for i in weak]
    return SfMResult(database, rec, sol, n_models, timings)
