"""Stage 4: refine predicted poses by bundle adjustment where the images have matches, and keep the
start the matches favour (``main``).

The recipe, in order:

1. ``prepare_database``: a copy of the matching database whose cameras hold the current intrinsics
   (PINHOLE for predicted ones, the SfM camera for registered ones, focal marked as a prior), matches
   re-verified under them and screened as stage 2 screens them (``verification.screen_pairs``:
   a pair no better than chance, or showing the same view, is not support), then weak two-view
   geometries deleted (< ``min_inliers`` inliers, or a
   configuration in ``drop_configs``, e.g. UNCALIBRATED: the intrinsics do not explain the matches),
   and contradicting ones: pairs whose two-view relative rotation differs from the current poses'
   by more than ``max_pair_disagreement_deg`` (60). A strong pair's own relative rotation is accurate
   (fox: < 0.3 deg), so such a pair either starts far outside the basin of BA (with this recipe on real
   sparse sets, starts > 30 deg off ended within 5 deg in a third of cases) or its matches lie on
   something that does not move with the object (the static background of a turntable capture, a
   symmetric part): BA would pull the image onto the wrong answer. Like the other rules this removes
   evidence, it never judges results.
2. ``refine_poses``: the posed images go into a pycolmap model at their current poses; three rounds of
   triangulation (``ignore_two_view_tracks=False``) + bundle adjustment with loosening-to-tightening
   thresholds (max angle error 10 -> 4 -> 2 deg, max reprojection error 100 -> 16 -> 4 px, Cauchy loss
   scale 10 -> 2 -> 1 px). Intrinsics are fixed; the SfM-registered images (or, without any, one
   reference image: the one with the most strong-pair inliers) are held fixed; every image has a
   position prior at its initial centre (sigma ``prior_sigma`` x the scene scale). After each round the
   model is re-anchored on the fixed images (the prior adjuster may move the whole model).
3. Structure, not scores, decides (``accept``): images are linked when they share >= ``min_shared_points``
   3-D points; a group of refined images not linked to the fixed images is fitted back onto its
   initial poses by a similarity (its internal geometry from BA, its placement from the prediction);
   an image is accepted (source "rays+ba") when it is in the anchored component or in such a group
   and has >= ``min_observations`` observations; otherwise it keeps its initial pose (source "rays").
   Accepting by "reprojection error went down" is not used: BA lowers it also when it fails.
4. A last triangulation at the final poses (thresholds of the last round, no BA) gives the points,
   the observations and the reprojection errors reported per image, and the evidence
   ``rayinit.stages.export.confidence`` grades: per refined image ``inliers_to_fixed``, its points that a
   fixed image also sees; for the reference, ``inliers_to_refined``, its points that an anchored refined
   image sees.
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

from rayinit import verification
from rayinit.database import (
    delete_two_view_geometries,
    image_cameras,
    read,
    strong_inliers,
    two_view_geometries,
    update_cameras,
)
from rayinit.image_set import ImageSet
from rayinit.io.colmap import colmap_camera
from rayinit.metrics import rotation_angle_deg
from rayinit.record import Record
from rayinit.similarity import fit_similarity
from rayinit.solution import Solution, linked_components, set_points, shared_points
from rayinit.support import STRONG_INLIERS, Starts, pair_inliers

log = logging.getLogger("rayinit")

confs = {
    "default": {
        # False: the starts as stage 3 placed them (``--no-refine``); the start is still chosen
        "enabled": True,
        "min_inliers": STRONG_INLIERS,
        "drop_configs": ("UNCALIBRATED", "DEGENERATE", "UNDEFINED", "WATERMARK"),
        # (max angle error deg, max reprojection error px, Cauchy loss scale px) per round
        "rounds": ((10.0, 100.0, 10.0), (4.0, 16.0, 2.0), (2.0, 4.0, 1.0)),
        "prior_sigma": 0.1,
        "min_shared_points": 5,
        "min_observations": 10,
        "max_iterations": 50,
        "max_pair_disagreement_deg": 60.0,
        "num_threads": 2,
        "seed": 0,
    },
}


def _config_name(geometry) -> str:
    return pycolmap.TwoViewGeometryConfiguration(geometry.config).name


# ----------------------------------------------------------------------------------------------------
# database


def prepare_database(conf: dict, source: str | os.PathLike, database: str | os.PathLike,
                     solution: Solution, image_set: ImageSet, screening: dict | None = None) -> dict:
    """Copy ``source`` to ``database`` with the solution's intrinsics in its cameras (prior focal), re-run
    geometric verification under them, screen the pairs by ``screening`` (``verification.screen_pairs``; the
    rule ``source`` was screened by) and delete the weak two-view geometries. Returns counts."""
    conf = {**confs["default"], **conf}
    database = Path(database)
    database.unlink(missing_ok=True)
    shutil.copyfile(source, database)
    images = image_cameras(database, image_set)
    first: dict[int, int] = {}
    for i, camera in sorted(images.values(), key=lambda v: (solution.sources[v[0]] != "sfm",
                                                            image_set[v[0]].work_name)):
        first.setdefault(camera.camera_id, i)
    cameras = []
    for camera_id, i in first.items():
        camera = colmap_camera(solution.K[i], solution.dist[i], image_set[i].work_size, camera_id)
        camera.has_prior_focal_length = True
        cameras.append(camera)
    update_cameras(database, cameras)
    # pycolmap's default two-view options, with each pair's relative pose (``_disagreement``)
    verification.verify({"num_threads": conf["num_threads"], "seed": conf.get("seed", 0),
                         "two_view": {"compute_relative_pose": True}}, database)
    verification.screen_pairs(database, image_set, screening, quiet=True)  # chance, the same view: no support
    index = {iid: i for iid, (i, _) in images.items()}
    kept, dropped, contradicting, deleted = 0, 0, 0, []
    for a, b, geometry in two_view_geometries(database):
        weak = len(geometry.inlier_matches) < conf["min_inliers"]
        if weak or _config_name(geometry) in conf["drop_configs"]:
            deleted.append((a, b))
            dropped += 1
        elif (_disagreement(geometry, solution, index.get(a), index.get(b))
              > conf["max_pair_disagreement_deg"]):
            deleted.append((a, b))
            contradicting += 1
        else:
            kept += 1
    delete_two_view_geometries(database, deleted)
    return {"strong_pairs": kept, "dropped_pairs": dropped, "contradicting_pairs": contradicting}


def _disagreement(geometry, solution: Solution, i: int | None, j: int | None) -> float:
    """Angle (deg) between a two-view geometry's relative rotation (camera i -> j) and the solution's
    R_j R_i^T; 0 where either is unknown."""
    pose = geometry.cam2_from_cam1
    if pose is None or i is None or j is None or not (solution.posed[i] and solution.posed[j]):
        return 0.0
    rel = solution.R[j] @ solution.R[i].T
    return float(rotation_angle_deg(rel.T @ pose.rotation.matrix()))


# ----------------------------------------------------------------------------------------------------
# the model


def _set_pose(rec: pycolmap.Reconstruction, image_id: int, R: np.ndarray, t: np.ndarray) -> None:
    image = rec.images[image_id]
    rec.frames[image.frame_id].rig_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(R), t)


def _poses(rec: pycolmap.Reconstruction, ids: dict[int, int], n: int) -> tuple[np.ndarray, np.ndarray]:
    R, t = np.tile(np.eye(3), (n, 1, 1)), np.zeros((n, 3))
    for iid, i in ids.items():
        pose = rec.images[iid].cam_from_world().matrix()
        R[i], t[i] = pose[:, :3], pose[:, 3]
    return R, t


def build_reconstruction(database: str | os.PathLike, solution: Solution, image_set: ImageSet
                         ) -> tuple[pycolmap.Reconstruction, dict[int, int]]:
    """A pycolmap model of the posed images at their solution poses, ids, cameras and keypoints from the
    database. Returns it and {image_id: index into image_set}."""
    rec = pycolmap.Reconstruction()
    ids: dict[int, int] = {}
    keypoints = read(database, image_set).keypoints
    for iid, (i, camera) in image_cameras(database, image_set).items():
        if not solution.posed[i]:
            continue
        if not rec.exists_camera(camera.camera_id):
            rec.add_camera_with_trivial_rig(camera)
        image = pycolmap.Image(name=image_set[i].work_name, keypoints=keypoints[iid],
                               camera_id=camera.camera_id, image_id=iid)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(solution.R[i]),
                                                                 solution.t[i]))
        ids[iid] = i
    return rec, ids


def _triangulation_options(conf: dict, angle: float, reproj: float) -> pycolmap.IncrementalPipelineOptions:
    options = pycolmap.IncrementalPipelineOptions()
    options.num_threads = conf["num_threads"]
    tri = options.triangulation
    tri.ignore_two_view_tracks = False
    tri.create_max_angle_error = tri.continue_max_angle_error = angle
    tri.merge_max_reproj_error = tri.complete_max_reproj_error = reproj
    options.mapper.filter_max_reproj_error = reproj
    return options


def triangulate(conf: dict, rec: pycolmap.Reconstruction, database: str | os.PathLike, image_dir: Path,
                work_dir: Path, angle: float, reproj: float) -> pycolmap.Reconstruction:
    """Points from the database's verified matches at the model's (held) poses; replaces all points."""
    out = work_dir / "triangulated"
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    return pycolmap.triangulate_points(rec, str(database), str(image_dir), str(out), clear_points=True,
                                       options=_triangulation_options(conf, angle, reproj))


def bundle_adjust(conf: dict, rec: pycolmap.Reconstruction, fixed_ids: set[int],
                  prior_centers: dict[int, np.ndarray], sigma: float, loss_scale: float) -> None:
    """BA (in place) with intrinsics fixed, the ``fixed_ids`` images' poses fixed and a position prior
    (isotropic ``sigma``) at ``prior_centers[image_id]``; Cauchy loss of scale ``loss_scale`` px."""
    options = pycolmap.BundleAdjustmentOptions()
    options.refine_focal_length = options.refine_principal_point = options.refine_extra_params = False
    options.print_summary = False
    options.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
    options.ceres.loss_function_scale = loss_scale
    options.ceres.solver_options.max_num_iterations = conf["max_iterations"]
    options.ceres.solver_options.num_threads = conf["num_threads"]
    config = pycolmap.BundleAdjustmentConfig()
    priors = []
    for iid, image in rec.images.items():
        if image.num_points3D == 0:
            continue
        config.add_image(iid)
        config.set_constant_cam_intrinsics(image.camera_id)
        if iid in fixed_ids:
            config.set_constant_rig_from_world_pose(image.frame_id)
        priors.append(pycolmap.PosePrior(
            position=prior_centers[iid], position_covariance=np.eye(3) * sigma**2,
            coordinate_system=pycolmap.PosePriorCoordinateSystem.CARTESIAN, corr_data_id=image.data_id))
    if len(config.images) < 2:
        return
    adjuster = pycolmap.create_pose_prior_bundle_adjuster(
        options, pycolmap.PosePriorBundleAdjustmentOptions(), config, priors, rec)
    adjuster.solve()


def _reanchor(rec: pycolmap.Reconstruction, fixed_ids: list[int], R0: dict, t0: dict) -> None:
    """Move the whole model so the fixed images are back at their initial poses (a similarity fitted on
    them; rigid from the one camera where there is one), then reset them exactly."""
    R = np.stack([rec.images[i].cam_from_world().rotation.matrix() for i in fixed_ids])
    t = np.stack([rec.images[i].cam_from_world().translation for i in fixed_ids])
    Ri, ti = np.stack([R0[i] for i in fixed_ids]), np.stack([t0[i] for i in fixed_ids])
    if len(fixed_ids) >= 2:
        sim = fit_similarity(R, t, Ri, ti)
        s, Q, T = sim.scale, sim.rotation, sim.translation
    else:  # X_new = Q X + T with R0 Q = R and t = R0 T + t0
        s, Q = 1.0, Ri[0].T @ R[0]
        T = Ri[0].T @ (t[0] - ti[0])
    rec.transform(pycolmap.Sim3d(s, pycolmap.Rotation3d(Q), T))
    for i in fixed_ids:
        _set_pose(rec, i, R0[i], t0[i])


def _linked_groups(conf: dict, rec: pycolmap.Reconstruction, ids: dict[int, int], fixed_ids: set[int],
                   R0: dict, t0: dict, R_ba: np.ndarray, t_ba: np.ndarray) -> tuple[set[int], set[int]]:
    """The image ids linked (``min_shared_points``) to the fixed images, and those of other groups of >= 2,
    whose bundle-adjusted world-to-camera poses ``R_ba``, ``t_ba`` (per image index) are fitted back, in
    place, onto their initial poses ``R0``, ``t0`` (per image id) by a similarity."""
    anchored: set[int] = set()
    fitted: set[int] = set()
    for group in linked_components(rec, conf["min_shared_points"]):
        if group & fixed_ids:
            anchored |= group
        elif len(group) >= 2:
            members = sorted(group)
            idx = [ids[iid] for iid in members]
            R_init = np.stack([R0[iid] for iid in members])
            t_init = np.stack([t0[iid] for iid in members])
            sim = fit_similarity(R_ba[idx], t_ba[idx], R_init, t_init)
            R_ba[idx], t_ba[idx] = sim.apply(R_ba[idx], t_ba[idx])
            fitted |= group
    return anchored, fitted


def refine_poses(conf: dict, solution: Solution, image_set: ImageSet, database: str | os.PathLike,
                 work_dir: str | os.PathLike) -> Solution:
    """Refine the images whose source is "rays" against the prepared ``database`` (``prepare_database``);
    see the module docstring. World-to-camera OpenCV poses, K in work pixels, as ``Solution``."""
    conf = {**confs["default"], **conf}
    work_dir = Path(work_dir)
    t_start = time.perf_counter()
    sol = solution.copy()
    rec, ids = build_reconstruction(database, sol, image_set)
    refine_ids = [iid for iid, i in ids.items() if sol.sources[i] == "rays"]
    fixed_ids = [iid for iid, i in ids.items() if sol.sources[i] != "rays"]
    info: dict = {"refined": 0, "images": {}}
    if not refine_ids:
        sol.info["refine"] = info
        return sol
    if not fixed_ids:
        inliers = strong_inliers(database)
        fixed_ids = [max(refine_ids, key=lambda iid: (inliers.get(iid, 0), -iid))]
        refine_ids = [iid for iid in refine_ids if iid not in fixed_ids]
        info["reference"] = image_set[ids[fixed_ids[0]]].name
        info["images"][info["reference"]] = {"accepted": False, "reason": "reference (held fixed)",
                                             "observations_ba": 0}
    R0 = {iid: sol.R[i].copy() for iid, i in ids.items()}
    t0 = {iid: sol.t[i].copy() for iid, i in ids.items()}
    centers = {iid: sol.centers[i] for iid, i in ids.items()}
    sigma = conf["prior_sigma"] * sol.scene_scale()
    rounds = []
    for angle, reproj, loss in conf["rounds"]:
        rec = triangulate(conf, rec, database, image_set.work_dir, work_dir, angle, reproj)
        n_points = rec.num_points3D()
        if n_points:
            bundle_adjust(conf, rec, set(fixed_ids), centers, sigma, loss)
            _reanchor(rec, fixed_ids, R0, t0)
        rounds.append({"max_angle_error": angle, "max_reproj_error": reproj, "points": n_points})
    info["rounds"] = rounds
    # structural acceptance
    R_ba, t_ba = _poses(rec, ids, len(image_set))
    obs = {iid: rec.images[iid].num_points3D for iid in ids}
    anchored, fitted = _linked_groups(conf, rec, ids, set(fixed_ids), R0, t0, R_ba, t_ba)
    for iid in refine_ids:
        i = ids[iid]
        linked = iid in anchored or iid in fitted
        accepted = linked and obs[iid] >= conf["min_observations"]
        reason = ("anchored" if iid in anchored else "fitted back") if accepted else (
            "no observations" if obs[iid] == 0 else
            f"{obs[iid]} observations < {conf['min_observations']}" if linked else "not linked")
        if accepted:
            sol.R[i], sol.t[i], sol.sources[i] = R_ba[i], t_ba[i], "rays+ba"
        info["images"][image_set[i].name] = {"accepted": bool(accepted), "reason": reason,
                                             "observations_ba": int(obs[iid])}
        _set_pose(rec, iid, sol.R[i], sol.t[i])
    if "reference" in info:
        info["images"][info["reference"]]["observations_ba"] = int(obs[fixed_ids[0]])
    for iid in fixed_ids:
        _set_pose(rec, iid, R0[iid], t0[iid])
    info["refined"] = int(sum(v["accepted"] for v in info["images"].values()))
    # final points at the decided poses
    angle, reproj, _ = conf["rounds"][-1]
    rec = triangulate(conf, rec, database, image_set.work_dir, work_dir, angle, reproj)
    accepted = {iid for iid in refine_ids if info["images"][image_set[ids[iid]].name]["accepted"]}
    for iid in refine_ids:
        info["images"][image_set[ids[iid]].name]["inliers_to_fixed"] = shared_points(rec, iid, set(fixed_ids))
    if "reference" in info:
        info["images"][info["reference"]]["inliers_to_refined"] = shared_points(rec, fixed_ids[0],
                                                                                 accepted & anchored)
    set_points(sol, rec, image_set)
    info["points"] = int(rec.num_points3D())
    info["seconds"] = time.perf_counter() - t_start
    sol.info = {**sol.info, "refine": info}
    log.info("refinement: %d of %d predicted images refined by BA, %d points", info["refined"],
             len(refine_ids), info["points"])
    return sol


@dataclass
class Refined:
    """Stage 4's output: the solution kept, and the stage's record (report.json's "refinement" and the
    guidance record's "refined_from"; the seconds of "refine")."""

    solution: Solution
    record: Record = field(default_factory=Record)


def main(conf: dict, starts: Starts, image_set: ImageSet, work_dir: str | os.PathLike) -> Refined:
    """The stage on stage 3's ``starts``: each candidate refined (``prepare_database`` + ``refine_poses``,
    each in its own database in ``work_dir``: preparing it drops pairs that contradict its poses; not
    where ``conf["enabled"]`` is False or there are no matches), then the one kept (``choose_start`` on
    the guidance matches within ``starts.guide["inlier_px"]`` of each one's epipolar lines)."""
    conf = {**confs["default"], **conf}
    work = Path(work_dir)
    candidates = dict(starts.candidates)
    refining = conf["enabled"] and starts.database is not None
    all_stats, record = {}, Record()
    if refining:
        log.info("[refine] bundle adjustment of the predicted poses on the verified matches ...")
        t0 = time.perf_counter()
        for k, (name, candidate) in enumerate(candidates.items()):
            suffix = "" if k == 0 else f"_{name}"
            all_stats[name] = prepare_database(conf, starts.database, work / f"refine{suffix}.db", candidate,
                                               image_set, starts.screening)
            candidates[name] = refine_poses(conf, candidate, image_set, work / f"refine{suffix}.db",
                                            work / f"refine{suffix}")
        record.timings["refine"] = time.perf_counter() - t0
    kept = next(iter(candidates))
    support = starts.supports[kept]
    if len(candidates) > 1:
        kept, chosen = _choose(candidates, starts, refining)
        record.report["prediction"] = {"guidance": {"refined_from": chosen}}
        support = starts.supports[kept]
    solution = candidates[kept]
    if refining:
        summary = {k: v for k, v in solution.info["refine"].items() if k != "images"}
        record.report["refinement"] = {**all_stats[kept], **summary}
        predicted = solution.sources.count("rays") + solution.sources.count("rays+ba")
        log.info("[refine] %d strong pairs; %d of %d predicted images refined in %.1f s",
                 all_stats[kept]["strong_pairs"], solution.sources.count("rays+ba"), predicted,
                 record.timings["refine"])
    elif not starts.verified_pairs and not starts.pairs:
        log.info("[rays] no matches between the images: the prediction is the answer")
    solution.info["guided"] = {image_set[i].name: {"energy": s["energy"], "matches": s["inliers"]}
                               for i, s in support.items() if s["supported"]}
    return Refined(solution, record)


def _choose(candidates: dict[str, Solution], starts: Starts, refined: bool) -> tuple[str, dict]:
    """The start kept (``choose_start``) and the report's record of the choice."""
    g = starts.guide
    fits = {name: sum(pair_inliers(sol.R, sol.t, sol.K, starts.pairs, g["inlier_px"]))
            for name, sol in candidates.items()}
    backed = {name: sol.sources.count("rays+ba") + sum(
                  s["supported"] for i, s in starts.supports[name].items() if sol.sources[i] == "rays")
              for name, sol in candidates.items()}
    kept = choose_start(fits, backed, g["min_gain"])
    chosen = {"kept": kept, "matches_within_px": fits, "supported_images": backed, "min_gain": g["min_gain"]}
    counts = ", ".join(f"{name} {v}" for name, v in fits.items())
    log.info("[%s] matches on the epipolar lines%s: %s; the %s kept", "refine" if refined else "rays",
             " after refinement" if refined else "", counts, kept)
    return kept, chosen


def choose_start(fits: dict[str, int], backed: dict[str, int], min_gain: int) -> str:
    """The start kept among refined candidates (in order, the first the prediction as the model made it):
    ``fits`` their matches within the inlier distance of their epipolar lines, ``backed`` their predicted
    images the matches support (refined by BA, or guided). The one with the most fits replaces the first
    only where it has at least ``min_gain`` more and backs an image (as the anchored pass takes a guided
    pose only where the matches support it); else the first stays."""
    first, best = next(iter(fits)), max(fits, key=fits.get)
    return best if fits[best] >= fits[first] + min_gain and backed[best] > 0 else first
