"""Two-view verification of the matching database, and the screening of its verified pairs: written
once for the stages that verify (stage 2's features, ``rayinit.stages.sfm.features``, under the SfM
conf's options; the refinement, ``rayinit.stages.refine``, under each start's intrinsics) and for the
match support that applies the same rule (``rayinit.support``).

``verify``: pycolmap's geometric verification of every matched pair (``two_view_options``).
``screen_pairs``: the two-view geometry of a pair no better than chance, or showing the same view,
deleted (``pair_verdict``, by the rule ``SCREENING`` or a features conf's own).
"""

from __future__ import annotations

import logging
import math
import os

import numpy as np
import pycolmap

from rayinit.database import UNINFORMATIVE, clear_two_view_geometries, delete_two_view_geometries, read
from rayinit.image_set import ImageSet

log = logging.getLogger("rayinit")


def set_option(options, key: str, value) -> None:
    """Set a (dotted, nested) pycolmap option; an unknown name is an error, not silently ignored."""
    *path, name = key.split(".")
    for part in path:
        options = getattr(options, part)
    if not hasattr(options, name):
        raise ValueError(f"unknown pycolmap option {key!r} for {type(options).__name__}")
    setattr(options, name, value)


def two_view_options(conf: dict) -> pycolmap.TwoViewGeometryOptions:
    """pycolmap's two-view geometry options: ``conf``'s seed and its ``two_view`` options (dotted names)."""
    options = pycolmap.TwoViewGeometryOptions()
    options.ransac.random_seed = conf["seed"]
    for key, value in conf["two_view"].items():
        set_option(options, key, value)
    return options


def verify(conf: dict, database: str | os.PathLike) -> None:
    """pycolmap's two-view verification of every matched pair, with ``conf``'s ``two_view`` options,
    ``num_threads`` and ``seed`` (an SfM conf's, or the refinement's own; replaces earlier two-view
    geometries)."""
    clear_two_view_geometries(database)
    verifier = pycolmap.GeometricVerifierOptions()
    verifier.num_threads = conf["num_threads"]
    pycolmap.geometric_verification(str(database), verifier_options=verifier,
                                    two_view_geometry_options=two_view_options(conf))


# ----------------------------------------------------------------------------------------------------
# screening the verified pairs: chance and the same view are not support

# A verified pair is kept only where chance would not give it (``pair_verdict``): the a-contrario test
# of ORSA (Moisan and Stival) on its match count n, inlier count k and the chance p that a match thrown
# into the inliers' region lands within the verification threshold of its epipolar line (a band, 2 x
# threshold x the region's diagonal / its area; a disc of the threshold for a homography), over every
# minimal sample: log10 NFA = log10((n - s) C(n, k) C(k, s) p^(k - s)) must stay under ``max_log10_nfa``.
# The region is the box of the pair's inliers in each image ("inliers"; "image": the whole image), so
# matches bunched in a corner (a learned matcher on images that share nothing) need many more inliers
# than matches spread over the scene. ``max_log10_nfa`` 0 is the a-contrario bound (fewer than one false
# alarm expected): SIFT's value; a learned matcher's conf sets its own (``screening_rule``). A pair whose
# inliers barely move (median displacement under ``min_motion`` of the image size: two re-encodings or
# copies of one photo) is the same view: its geometry holds no baseline. Tuned on the training split
# (benchmarks/pair_screening_tuning.py, BENCHMARKS.md section 11: no right pair moves less than 0.016).
SCREENING = {"max_log10_nfa": 0.0, "region": "inliers", "min_inlier_ratio": 0.0, "min_motion": 0.005,
             "threshold_px": 4.0}


_HOMOGRAPHY = ("PLANAR", "PANORAMIC", "PLANAR_OR_PANORAMIC")


def log10_nfa(n: int, k: int, p: float, sample: int) -> float:
    """log10 of the number of false alarms of ``k`` inliers among ``n`` matches for a model fitted to
    ``sample`` of them, each match an inlier by chance with probability ``p``."""
    if k <= sample or n <= sample:
        return float("inf")
    lg = math.lgamma
    ln = (math.log(n - sample) + lg(n + 1) - lg(k + 1) - lg(n - k + 1) + lg(k + 1) - lg(sample + 1)
          - lg(k - sample + 1) + (k - sample) * math.log(min(max(p, 1e-12), 1.0)))
    return ln / math.log(10)


def pair_verdict(rule: dict, n: int, k: int, config: str, size_i, size_j, extent_i, extent_j,
                 still: float | None) -> str | None:
    """Why a verified pair is not support ("same view", "chance"), or None where it is (``SCREENING``).
    Sizes and extents (the inliers' box) are (width, height) in pixels of each processing copy; ``still``
    the inliers' median displacement in image sizes."""
    if still is not None and still < rule["min_motion"]:
        return "same view"
    if n == 0 or k / n < rule["min_inlier_ratio"]:
        return "chance"
    sigma, plane = rule["threshold_px"], config in _HOMOGRAPHY
    chances = []
    for size, extent in ((size_i, extent_i), (size_j, extent_j)):
        w, h = (size if rule["region"] == "image" else np.maximum(extent, 2 * sigma))
        chances.append(math.pi * sigma**2 / (w * h) if plane else 2 * sigma * math.hypot(w, h) / (w * h))
    if log10_nfa(n, k, max(chances), 4 if plane else 7) > rule["max_log10_nfa"]:
        return "chance"
    return None


def screen_pairs(database: str | os.PathLike, image_set: ImageSet, rule: dict | None = None,
                 quiet: bool = False) -> dict:
    """Delete the two-view geometry of every verified pair that ``pair_verdict`` rejects (the pair keeps
    its raw matches), logged unless ``quiet``. Returns {"same_view": [[name, name], ...], "chance":
    [[name, name, matches, inliers], ...]} (the input files' names)."""
    rule = {**SCREENING, **(rule or {})}
    contents = read(database, image_set, putative=True)
    out: dict[str, list] = {"same_view": [], "chance": []}
    rejected = []
    for pair_id, (inliers, config) in contents.verified.items():
        a, b = pycolmap.pair_id_to_image_pair(pair_id)
        if config in UNINFORMATIVE or len(inliers) == 0 or a not in contents.index or b not in contents.index:
            continue
        i, j = contents.index[a], contents.index[b]
        pi, pj = contents.keypoints[a][inliers[:, 0]], contents.keypoints[b][inliers[:, 1]]
        size_i, size_j = np.array(image_set[i].work_size, float), np.array(image_set[j].work_size, float)
        still = float(np.median(np.linalg.norm(pi / size_i - pj / size_j, axis=1)))
        n = len(contents.putative.get(pair_id, inliers))
        why = pair_verdict(rule, n, len(inliers), config, size_i, size_j, np.ptp(pi, 0), np.ptp(pj, 0), still)
        if why == "same view":
            out["same_view"].append([image_set[i].name, image_set[j].name])
        elif why == "chance":
            out["chance"].append([image_set[i].name, image_set[j].name, n, len(inliers)])
        if why is not None:
            rejected.append((a, b))
    delete_two_view_geometries(database, rejected)
    if not quiet:
        for line in screening_warnings(out):
            log.warning("%s", line)
        if out["chance"]:
            log.info("[features] %d pair(s) verified no better than chance would, not used as support: %s",
                     len(out["chance"]), ", ".join(f"{a} / {b} ({k} of {n} matches)"
                                                   for a, b, n, k in out["chance"]))
    return out


def screening_warnings(screened: dict) -> list[str]:
    """The warning lines of a ``screen_pairs`` record (report.json's "warnings"): the pairs that show the
    same view (a pair at chance is expected, e.g. two sides of an object: logged, not warned)."""
    same = screened.get("same_view", [])
    if not same:
        return []
    return [f"{len(same)} pair(s) of images show the same view (their matches do not move: copies or "
            f"re-encodings of one photo?), no baseline, not used as support: "
            + ", ".join(f"{a} / {b}" for a, b in same)]
