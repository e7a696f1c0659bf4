"""The checks of stage 2 (``rayinit.stages.sfm``): checks of SfM models and the checked choice of
``--sfm auto`` (``choose``).

A candidate is the model one mapping strategy built on the shared database. Every registered image of
a candidate is checked on its own evidence (``image_stats``, ``decide``):

- ``observations``: it sees at least ``min_observations`` 3-D points, or, where it sees fewer (but at
  least ``two_view_min_observations``), the model agrees with the two-view geometry of its pairs: at
  least ``two_view_pairs`` of its verified pairs with another image of the model give a relative
  rotation (essential matrix of the pair's own inliers under the model's intrinsics,
  ``two_view_agreement``) within ``two_view_deg`` of the model's, and none is further off. Few points
  but the pairs' own geometry confirmed is a pose that rests on evidence (a calibrated lab capture
  whose five images see 14-25 points each was rejected by the points count alone);
- ``reprojection``: their mean reprojection error is at most ``max_reprojection_px``;
- ``cheirality``: at least ``min_in_front`` of them lie in front of the camera;
- ``triangulation``: at least ``min_wide_points`` of them are triangulated from rays at least
  ``min_tri_angle_deg`` apart (a pose resting only on near-parallel rays is not fixed by its points),
  and the median angle between each of its points' rays and the nearest other view of that point is
  at most ``max_nearest_angle_deg`` (SIFT does not match across such wide angles: a model that says
  its points were matched across them has the geometry wrong);
- ``linked``: it belongs to the largest group of images linked by pairs that share at least
  ``min_shared_points`` 3-D points (a global mapper can place two unlinked groups relative to each
  other on rotations alone, and get that wrong);
- ``two_view``: with ``two_view_veto_deg``, no more of its verified pairs contradict the model (their
  two-view rotation more than ``two_view_veto_deg`` off) than confirm it (a model that a mapper built
  from a few wrong geometries contradicts the image's other pairs);
- ``intrinsics``: its camera's focal lies within ``focal_ratio_exif`` (an EXIF prior) or
  ``focal_ratio_default`` (COLMAP's 1.2 x the longer side) times its prior, its principal point within
  ``max_principal_offset`` of the image size from the centre, and every distortion parameter within
  ``max_distortion`` (with few views a free focal trades against depth: a pose can pass every geometric
  check on a focal five times the truth and a radial k1 of 15).

A model of at most ``small_model`` passing images rests on one or a few two-view geometries: where a
permissive mapper built it (``small_model_strategies``: the few-view and global ones, which start and
register from fewer inliers than COLMAP's defaults), each of its images must see at least
``min_small_model_observations`` points. Where two candidates pose the same images, they must agree
(``agreement``): two models disagree on an image whose relative rotations to the other shared images
differ between them by more than ``max_disagreement_deg`` (median over the shared images). With
``disagreement="vote"`` (the default) an image keeps its pose in a candidate only where at most as many
other candidates disagree with it as agree (two candidates that disagree both lose the image, a third
that agrees with one of them decides; with ``ties_to_first``, where three or more candidates pose it
and no two of them agree, the first in ``sfm.AUTO_ORDER`` keeps it: no candidate has support from
another, and the first is COLMAP's own mapper with its strict thresholds, the answer a user gets
without rayinit); ``"both"`` fails it in every candidate of a disagreement, in
pair order, and ``"later"`` only in the candidate later in ``sfm.AUTO_ORDER``. The choice is the candidate
with the most images passing every check
(ties: the earlier one); only its passing images keep their poses, every other image goes to the learned
fallback. ``report`` records, per image, which strategy posed it and the outcome of each check, and per
candidate how many images it registered and passed.

The thresholds were set on sparse draws of the training scenes of ``configs/splits/train_real.json``
(``benchmarks/sfm_checks_tuning.py`` replays the rule on every strategy's evidence, per features conf:
``for_features``), choosing the variant with the highest rot@15 among those with fewer wrong images
than the rule it replaces (BENCHMARKS.md section 8). One exception,
stated in BENCHMARKS.md section 4: ``ties_to_first`` and ``max_nearest_angle_deg`` 90 (from 60) were
prompted by one validation draw (nerd_maryRose, N = 8: a correct COLMAP pose of a top-down view whose
SIFT matches span 84 deg, and three mappers that all disagree); on the training evidence they are
neutral (rot@15 27.7 %, 906 instead of 902 images posed, 23 instead of 22 wrong; no training draw
has such a tie).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pycolmap

from rayinit import two_view
from rayinit.database import PairMatches
from rayinit.image_set import ImageSet
from rayinit.metrics import rotation_angle_deg
from rayinit.solution import (
    NONE,
    Solution,
    linked_components,
    reconstruction_stats,
    solution_from_reconstruction,
)

_SIFT = {
    "min_observations": 20, "max_reprojection_px": 2.0, "min_in_front": 0.99, "min_tri_angle_deg": 2.0,
    "min_wide_points": 10, "max_nearest_angle_deg": 90.0,
    "max_disagreement_deg": 10.0, "disagreement": "vote", "ties_to_first": True,
    # the small-model rule (off: the two-view veto below does its job on direct evidence)
    "small_model": 0, "min_small_model_observations": 60,
    "small_model_strategies": ("incremental_fewview", "global", "global_fewview"),
    "min_shared_points": 15,
    # an image seeing fewer than min_observations points passes that check where at least
    # two_view_pairs of its pairs (>= two_view_min_inliers verified inliers) have a two-view relative
    # rotation within two_view_deg of the model's, none is further off, and it sees at least
    # two_view_min_observations points (0 pairs: off)
    "two_view_pairs": 1, "two_view_deg": 5.0, "two_view_min_inliers": 30, "two_view_min_observations": 10,
    # two_view_veto_deg: an image that sees fewer than two_view_veto_max_observations points fails where
    # more of its pairs are off by more than this than within it (0: off)
    # (60: an image seeing more is fixed by its points; wrong two-view geometries of a near-planar scene,
    # fox, vetoed two right images of 363 and 152 points; on the training evidence the same as no limit)
    "two_view_veto_deg": 20.0, "two_view_veto_max_observations": 60,
    # intrinsics (BENCHMARKS.md section 10): the true focals of the training scenes lie at 0.31-1.76 x the
    # default prior (0.37-2.11 x the longer side), their principal points within 0.12 of the size from
    # the centre (the ranges leave room: tighter ones rejected right images); max_distortion 1.0 (not 0.1,
    # 0.2, 0.5 or none) chosen on the training evidence
    "focal_ratio_default": (0.25, 3.0), "focal_ratio_exif": (0.5, 2.0), "max_principal_offset": 0.2,
    "max_distortion": 1.0,
}
# by name, as a features conf names them (rayinit.stages.sfm.features: its "checks"; "default" where it names
# none: for_features). XFeat + LighterGlue
# matches 3-10 times as many points as SIFT: two images count as linked where they share 50 3-D points
# (the rest as for SIFT; on its training evidence: rot@15 42.7 vs 45.6 %, wrong 6.3 vs 22.0 % of posed
# images against the SIFT-tuned rule before the two-view evidence); the cascade's database holds its first
# pass, XFeat + LighterGlue, and where images were left out ALIKED + LightGlue matches of the same density
confs = {"default": _SIFT, "sift": _SIFT, "xfeat-lighterglue": {**_SIFT, "min_shared_points": 50}}
TRI_ANGLES = (1, 2, 4, 8)  # degrees: image_stats counts points triangulated at least this wide
LINKS = (5, 15, 50)  # shared 3-D points: image_stats groups images linked by at least this many


@dataclass
class Candidate:
    """The model (or None) one strategy built, its number of models and mapping seconds."""

    strategy: str
    reconstruction: pycolmap.Reconstruction | None
    n_models: int = 0
    seconds: float = 0.0
    stats: dict = field(default_factory=dict)  # image index -> image_stats record


@dataclass
class Choice:
    """The chosen model reduced to the images that passed, as a Solution, and the report."""

    strategy: str | None
    reconstruction: pycolmap.Reconstruction | None
    solution: Solution
    n_models: int
    report: dict

    @property
    def complete(self) -> bool:
        return bool(self.solution.posed.all())


def for_features(name: str) -> dict:
    """The checks' conf ``name`` (``confs``; a features conf's "checks": thresholds tuned on its evidence),
    ``default`` where there is none of that name."""
    return confs.get(name, confs["default"])


def image_stats(rec: pycolmap.Reconstruction, image_set: ImageSet, pairs: list[PairMatches] | None = None,
                below: int | None = None) -> dict[int, dict]:
    """Per registered image (index in ``image_set``): observations (2-D points with a 3-D point), their
    mean reprojection error (px), share in front of the camera, how many have a triangulation angle
    (largest angle between two of the point's viewing rays) of at least 1, 2, 4 and 8 degrees, the
    median over its points of the angle to the nearest other view of the point (the baseline across
    which the point was matched), the rank of its linked group (``_group_ranks``) and, with the
    verified ``pairs``, its agreement with their two-view geometries (``two_view_agreement``; only for
    images seeing fewer than ``below`` points where given: the rules read it only there)."""
    names = {name: i for i, name in enumerate(image_set.work_names)}
    angle_of, nearest = _track_angles(rec)
    groups = {k: _group_ranks(rec, k) for k in LINKS}
    _, reprojection = reconstruction_stats(rec, image_set)
    out = {}
    for im in rec.images.values():
        if not im.has_pose or im.name not in names:
            continue
        pose = im.cam_from_world().matrix()
        ids = [p.point3D_id for p in im.points2D if p.has_point3D()]
        X = np.array([rec.points3D[i].xyz for i in ids]).reshape(-1, 3)
        front = (X @ pose[2, :3] + pose[2, 3]) > 1e-9
        angles = np.array([angle_of[i] for i in ids])
        out[names[im.name]] = {
            "observations": len(ids),
            "reprojection_px": float(reprojection[names[im.name]]),
            "in_front": float(front.mean()) if len(ids) else 0.0,
            **{f"points_over_{a}deg": int((angles >= a).sum()) for a in TRI_ANGLES},
            "median_nearest_angle_deg": float(np.median([nearest[i, im.image_id] for i in ids]))
            if ids else 0.0,
            **{f"group_rank_{k}": groups[k][im.image_id] for k in LINKS},
            **intrinsics_stats(rec.cameras[im.camera_id], image_set[names[im.name]]),
        }
    if pairs is not None:
        needed = {i for i, rec_i in out.items() if below is None or rec_i["observations"] < below}
        for i, found in two_view_agreement(rec, image_set, pairs, needed).items():
            out[i]["two_view"] = found
    return out


def intrinsics_stats(camera: pycolmap.Camera, image) -> dict:
    """A registered camera's intrinsics against the prior of its image (``InputImage``): where the prior
    comes from ("exif" / "default"), focal (mean of fx, fy) / prior focal, the principal point's offset
    from the centre (largest of |cx - W/2| / W, |cy - H/2| / H) and the largest absolute distortion
    parameter."""
    K = camera.calibration_matrix()
    extra = np.asarray(camera.params)[list(camera.extra_params_idxs())]
    return {"focal_prior": image.focal_prior,
            "focal_ratio": float((K[0, 0] + K[1, 1]) / 2 / image.prior_focal),
            "principal_offset": float(max(abs(K[0, 2] - camera.width / 2) / camera.width,
                                          abs(K[1, 2] - camera.height / 2) / camera.height)),
            "distortion": float(np.max(np.abs(extra))) if len(extra) else 0.0}


def intrinsics_pass(conf: dict, s: dict) -> bool:
    """The ``intrinsics`` check on an ``image_stats`` record (True for records without the statistics)."""
    if "focal_ratio" not in s:
        return True
    lo, hi = conf["focal_ratio_exif" if s["focal_prior"] == "exif" else "focal_ratio_default"]
    return bool(lo <= s["focal_ratio"] <= hi and s["principal_offset"] <= conf["max_principal_offset"]
                and s["distortion"] <= conf["max_distortion"])


def evidence_limit(conf: dict) -> int:
    """The number of points from which on no rule of ``conf`` reads an image's two-view evidence."""
    rule = conf["min_observations"] if conf["two_view_pairs"] > 0 else 0
    veto = conf["two_view_veto_max_observations"] if conf["two_view_veto_deg"] else 0
    return max(rule, veto)


def two_view_agreement(rec: pycolmap.Reconstruction, image_set: ImageSet, pairs: list[PairMatches],
                       images: set[int] | None = None) -> dict[int, list[list[float]]]:
    """Per registered image (index in ``image_set``; only those of ``images`` where given): [angle (deg),
    inliers] for every verified pair with
    another registered image whose matches give a relative pose (``two_view.relative_poses`` under the
    model's own intrinsics, at least 15 inliers): the angle between that relative rotation and the
    model's (world-to-camera rotations R_j R_i^T). A model that agrees with the pairs' own geometries
    rests on them, however few of its points an image sees."""
    names = {name: i for i, name in enumerate(image_set.work_names)}
    K = np.tile(np.eye(3), (len(image_set), 1, 1))
    rot = rotations(rec, image_set)
    for im in rec.images.values():
        if im.has_pose and im.name in names:
            K[names[im.name]] = rec.cameras[im.camera_id].calibration_matrix()
    wanted = set(rot) if images is None else set(rot) & set(images)
    usable = [p for p in pairs if p.i in rot and p.j in rot and (p.i in wanted or p.j in wanted)]
    out: dict[int, list[list[float]]] = {i: [] for i in sorted(wanted)}
    for r in two_view.relative_poses(usable, K, {"min_inliers": 15}):
        angle = float(rotation_angle_deg((rot[r.j] @ rot[r.i].T) @ r.R.T))
        for i in {r.i, r.j} & wanted:
            out[i].append([round(angle, 3), r.inliers])
    return out


def _track_angles(rec: pycolmap.Reconstruction) -> tuple[dict[int, float], dict[tuple[int, int], float]]:
    """Per 3-D point: its triangulation angle (the largest angle between two of its viewing rays, deg);
    per (point id, image id) of its track: the angle to the nearest other view of the point (0 for a
    single view). Tracks of one length at a time, as arrays."""
    centers = {im.image_id: im.projection_center() for im in rec.images.values() if im.has_pose}
    tracks: dict[int, list[tuple[int, list[int]]]] = {}
    for pid, point in rec.points3D.items():
        ids = [el.image_id for el in point.track.elements if el.image_id in centers]
        tracks.setdefault(len(ids), []).append((pid, ids))
    angle_of: dict[int, float] = {}
    nearest: dict[tuple[int, int], float] = {}
    for length, group in tracks.items():
        pids = [pid for pid, _ in group]
        if length < 2:
            angle_of |= dict.fromkeys(pids, 0.0)
            nearest |= {(pid, i): 0.0 for pid, ids in group for i in ids}
            continue
        xyz = np.array([rec.points3D[pid].xyz for pid in pids])
        rays = np.array([[centers[i] for i in ids] for _, ids in group]) - xyz[:, None]  # (P, L, 3)
        rays /= np.maximum(np.linalg.norm(rays, axis=2, keepdims=True), 1e-12)
        angles = np.degrees(np.arccos(np.clip(rays @ rays.transpose(0, 2, 1), -1.0, 1.0)))
        angle_of |= dict(zip(pids, angles.max(axis=(1, 2)).tolist(), strict=True))
        angles[:, np.arange(length), np.arange(length)] = np.inf
        closest = angles.min(axis=2)
        nearest |= {(pid, i): float(a) for (pid, ids), row in zip(group, closest, strict=True)
                    for i, a in zip(ids, row, strict=True)}
    return angle_of, nearest


def _group_ranks(rec: pycolmap.Reconstruction, min_shared: int) -> dict[int, int]:
    """Image id -> rank of its group among the groups of registered images linked by pairs that share
    >= ``min_shared`` 3-D points (``solution.linked_components``; 0: the largest group; ties: more
    observations first)."""
    posed = {im.image_id for im in rec.images.values() if im.has_pose}
    groups = [g & posed for g in linked_components(rec, min_shared) if g & posed]
    weight = {i: rec.images[i].num_points3D for i in posed}
    order = sorted(groups, key=lambda g: (len(g), sum(weight[i] for i in g)), reverse=True)
    return {i: rank for rank, group in enumerate(order) for i in group}


def _passes(conf: dict, s: dict) -> dict[str, bool]:
    key = f"points_over_{conf['min_tri_angle_deg']:g}deg"
    if key not in s:
        raise ValueError(f"min_tri_angle_deg must be one of {TRI_ANGLES}, got {conf['min_tri_angle_deg']}")
    if conf["min_shared_points"] not in LINKS:
        raise ValueError(f"min_shared_points must be one of {LINKS}, got {conf['min_shared_points']}")
    agree, contradict = _two_view_votes(conf, s, conf["two_view_deg"])
    within, beyond = _two_view_votes(conf, s, conf["two_view_veto_deg"])
    vetoed = bool(conf["two_view_veto_deg"]) and beyond > within and \
        s["observations"] < conf["two_view_veto_max_observations"]
    return {"observations": s["observations"] >= conf["min_observations"] or (
                conf["two_view_pairs"] > 0 and agree >= conf["two_view_pairs"] and not contradict
                and s["observations"] >= conf["two_view_min_observations"]),
            "reprojection": bool(s["reprojection_px"] <= conf["max_reprojection_px"]),
            "cheirality": s["in_front"] >= conf["min_in_front"],
            "triangulation": bool(s[key] >= conf["min_wide_points"]
                                  and s["median_nearest_angle_deg"] <= conf["max_nearest_angle_deg"]),
            "linked": s[f"group_rank_{conf['min_shared_points']}"] == 0,
            "two_view": not vetoed, "intrinsics": intrinsics_pass(conf, s)}


def _two_view_votes(conf: dict, s: dict, max_deg: float) -> tuple[int, int]:
    """(pairs of the image whose two-view relative rotation is within ``max_deg`` of the model's, pairs
    further off), counting pairs of at least ``two_view_min_inliers`` inliers."""
    found = [deg for deg, inliers in s.get("two_view", []) if inliers >= conf["two_view_min_inliers"]]
    agree = sum(deg <= max_deg for deg in found)
    return agree, len(found) - agree


def rotations(rec: pycolmap.Reconstruction, image_set: ImageSet) -> dict[int, np.ndarray]:
    """Image index in ``image_set`` -> world-to-camera rotation of every registered image of ``rec``."""
    names = {name: i for i, name in enumerate(image_set.work_names)}
    return {names[im.name]: im.cam_from_world().rotation.matrix() for im in rec.images.values()
            if im.has_pose and im.name in names}


def agreement(rot_a: dict[int, np.ndarray], rot_b: dict[int, np.ndarray]) -> dict[int, float]:
    """Per image posed by both models (world-to-camera rotations, any world frames): the median over the
    other shared images j of the angle between R_i R_j^T in one model and in the other (deg)."""
    shared = sorted(set(rot_a) & set(rot_b))
    if len(shared) < 2:
        return {}
    out = {}
    for i in shared:
        errs = [rotation_angle_deg((rot_a[i] @ rot_a[j].T) @ (rot_b[i] @ rot_b[j].T).T)
                for j in shared if j != i]
        out[i] = float(np.median(errs))
    return out


def decide(conf: dict, evidence: list[tuple[str, dict[int, dict], dict[int, np.ndarray]]]
           ) -> tuple[str | None, dict[str, dict[int, dict]], dict]:
    """The rule of the module docstring on plain evidence: per candidate, in order, (strategy, image
    index -> ``image_stats`` record, image index -> world-to-camera rotation). Returns the chosen
    strategy (None when no candidate has 2 passing images), per strategy and image the outcome of each
    check, and the disagreements found (strategy -> image -> degrees)."""
    checks = {name: {i: {**_passes(conf, s), "agreement": True} for i, s in stats.items()}
              for name, stats, _ in evidence}
    rotations = {name: rot for name, _, rot in evidence}
    names = [name for name, _, _ in evidence]
    disagreements: dict[str, dict[int, float]] = {}
    vote = conf["disagreement"] == "vote"

    def passing_rotations(name: str) -> dict[int, np.ndarray]:
        return {i: R for i, R in rotations[name].items() if all(checks[name][i].values())}

    ok = {name: passing_rotations(name) for name in names}  # vote: every comparison on the same images
    tally = {name: {} for name in names}  # vote: strategy -> image -> [agreeing, disagreeing] candidates
    for a, first in enumerate(names):
        for second in names[a + 1:]:
            if not vote:  # pairs in order: an image that lost an earlier comparison takes no part
                ok = {name: passing_rotations(name) for name in (first, second)}
            for i, err in agreement(ok[first], ok[second]).items():
                bad = err > conf["max_disagreement_deg"]
                for name in (first, second):
                    tally[name].setdefault(i, [0, 0])[bad] += 1
                if bad:
                    for name in (second,) if conf["disagreement"] == "later" else (first, second):
                        disagreements.setdefault(name, {})[i] = round(err, 2)
                        if not vote:
                            checks[name][i]["agreement"] = False
    for name in names if vote else ():
        for i, (agree, disagree) in tally[name].items():
            checks[name][i]["agreement"] = disagree <= agree
    if vote and conf["ties_to_first"]:  # >= 3 candidates, all pairwise disagreeing: the first stands
        for i in sorted({i for name in names for i in tally[name]}):
            votes = [tally[name][i] for name in names if i in tally[name]]
            if len(votes) >= 3 and all(a == 0 for a, _ in votes):
                first = next(name for name in names if i in tally[name])
                checks[first][i]["agreement"] = True
    for name, stats, _ in evidence:  # a model of two or three images rests on few geometries: more points
        kept = [i for i, c in checks[name].items() if all(c.values())]
        if name in conf["small_model_strategies"] and 0 < len(kept) <= conf["small_model"] and \
                min(stats[i]["observations"] for i in kept) < conf["min_small_model_observations"]:
            for i in kept:
                checks[name][i]["observations"] = False
    passing = {name: sum(all(c.values()) for c in checks[name].values()) for name in names}
    best = max(names, key=lambda name: passing[name], default=None)
    return (best if best is not None and passing[best] >= 2 else None), checks, disagreements


def choose(conf: dict, candidates: list[Candidate], image_set: ImageSet,
           pairs: list[PairMatches] | None = None) -> Choice:
    """The checked choice among ``candidates`` (module docstring); the chosen model keeps only the images
    that passed (the others are de-registered from a copy). ``pairs``: the database's verified pairs, for
    the two-view evidence (None: none)."""
    n = len(image_set)
    evidence = []
    for cand in candidates:
        if cand.reconstruction is None:
            continue
        if not cand.stats:
            cand.stats = image_stats(cand.reconstruction, image_set, pairs, evidence_limit(conf))
        evidence.append((cand.strategy, cand.stats, rotations(cand.reconstruction, image_set)))
    chosen, checks, disagreements = decide(conf, evidence)
    rec, sol = None, Solution.empty(n)
    if chosen is not None:
        rec = pycolmap.Reconstruction(next(c for c in candidates if c.strategy == chosen).reconstruction)
        keep = {image_set[i].work_name for i, c in checks[chosen].items() if all(c.values())}
        for image in rec.images.values():
            if image.has_pose and image.name not in keep:
                rec.deregister_frame(image.frame_id)
        sol = solution_from_reconstruction(rec, image_set)
    report = {
        "chosen": chosen,
        "candidates": [{"strategy": c.strategy, "models": c.n_models, "seconds": round(c.seconds, 3),
                        "registered": len(checks.get(c.strategy, {})),
                        "passed": sum(all(v.values()) for v in checks.get(c.strategy, {}).values())}
                       for c in candidates],
        "images": [_image_report(i, chosen, checks, candidates) for i in range(n)],
        "disagreement_deg": disagreements,
    }
    sol.info["sfm_untrusted"] = [image_set[i].name for i in checks.get(chosen, {}) if sol.sources[i] == NONE]
    return Choice(chosen, rec, sol, next((c.n_models for c in candidates if c.strategy == chosen), 0), report)


def _image_report(i: int, chosen: str | None, checks: dict, candidates: list[Candidate]) -> dict:
    posed = chosen is not None and i in checks[chosen] and all(checks[chosen][i].values())
    rec = {"strategy": chosen if posed else None}
    for cand in candidates:
        if i in checks.get(cand.strategy, {}):
            rec[cand.strategy] = {"checks": checks[cand.strategy][i],
                                  "stats": {k: round(v, 3) if isinstance(v, float) else v
                                            for k, v in cand.stats[i].items()}}
    return rec


def unchecked(candidate: Candidate, image_set: ImageSet) -> Choice:
    """A strategy's model taken as it is (no checks): every registered image keeps its pose."""
    rec = candidate.reconstruction
    sol = solution_from_reconstruction(rec, image_set) if rec is not None else Solution.empty(len(image_set))
    report = {"chosen": candidate.strategy if rec is not None else None, "verified": False,
              "candidates": [{"strategy": candidate.strategy, "models": candidate.n_models,
                              "seconds": round(candidate.seconds, 3), "registered": int(sol.posed.sum())}]}
    return Choice(report["chosen"], rec, sol, candidate.n_models, report)

