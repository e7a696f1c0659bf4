"""Stage 3: the learned fallback, for the images SfM did not pose (every image in ``--mode rays``).

Reads the image set (stage 1), the matching database (stage 2a; in ``--mode rays`` this stage runs the
features stage itself where the matches are needed) and the SfM result (2b, or None). Writes
``Starts``: the candidate solutions stage 4 refines and chooses from, each with the matches' support
of its predicted images. In order:

1. ``predict``: the ray model's cameras for every image (world-to-camera OpenCV in the model's
   normalised world, K in processing pixels), steered by the guidance matches (``rayinit.guidance``:
   an epipolar energy on the rays of every match, lowered by Adam steps of the cameras, as
   ``GUIDANCE[name]`` says); with several samples the one of lowest energy (guided) or the one most
   consistent with the verified matches (``select_sample``).
2. ``align.merge``: the prediction placed into the SfM model's world by a similarity fitted on the
   images both pose (no SfM: the prediction's own world).
3. The starts: "start", the chosen sample's cameras before the final guidance pass (where the matches
   favour nothing, the prediction stays as the model made it); "guided" (or "prediction" without
   matches), with partial SfM guided once more in the SfM world with the SfM cameras fixed
   (``anchored_guidance``: a predicted camera takes that pose only where the matches then support
   it); "two-view", the cameras chained from the strong verified pairs' own relative poses
   (``rayinit.stages.two_view``), then the final guidance pass.

A predicted image is supported by the matches where at least ``min_inliers`` of its guidance matches,
and ``min_share`` of them, lie within ``inlier_px`` (Sampson, processing pixels) of the epipolar lines
of its cameras (``guided_support``).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rayinit.epipolar import fundamental_matrix, sampson_distances
from rayinit.solution import Solution
from rayinit.stages import align, features, sfm, two_view
from rayinit.stages.images import ImageSet
from rayinit.stages.matches import PairMatches, by_pair, guidance_matches, verified_matches

log = logging.getLogger("rayinit")

METHODS = ("diffusion", "regression")
# --guidance NAME: the ``rayinit.guidance`` conf of the steps inside the sampler (after every x0
# prediction) and of the final pass on each sample; None: not done
GUIDANCE = {"final": {"sampler": None, "final": "default"},
            "sampler": {"sampler": "sampler", "final": "default"},
            "off": {"sampler": None, "final": None}}
GUIDANCE_NAMES = tuple(GUIDANCE)
# which matches guide the prediction (rayinit.stages.matches) and when a guided image counts as
# supported: at least min_inliers of its matches, and min_share of them, within inlier_px (Sampson,
# processing pixels) of the guided cameras' epipolar lines (a share, as a turn about the baseline's
# normal keeps many matches on their lines); stage 4 replaces the first start by another only where its
# refined cameras put at least min_gain more matches within inlier_px and support one of its images
GUIDE = {"min_verified": 15, "min_putative": 8, "max_per_pair": 400, "min_inliers": 30, "min_share": 0.5,
         "inlier_px": 2.0, "min_gain": 30}

confs = {
    "default": {"predict": {"steps": 10}, "guide": GUIDE, "align": align.confs["default"],
                "matches": sfm.confs["matches_only"], "model": "default", "method": "diffusion",
                "samples": 1, "device": "cpu", "seed": 0, "guidance": "final",
                # whether stage 4 refines: then the matches are needed even without guidance
                "refine": True,
                # the verified matches that choose among several unguided samples: pairs with this many
                "sample_min_inliers": 30},
}


class PredictionFailed(ValueError):
    """The learned prediction raised (e.g. degenerate rays): the run stops with this one line."""


@dataclass
class Starts:
    """Stage 3's output: the candidate solutions in order (the first stays unless stage 4 finds another
    clearly better), per candidate the support of its predicted images (``guided_support``), the
    guidance matches and the matching database (None: no matches)."""

    candidates: dict[str, Solution]
    supports: dict[str, dict[int, dict]]
    pairs: list[PairMatches]
    database: Path | None
    verified_pairs: int
    screening: dict = field(default_factory=lambda: dict(features.SCREENING))  # the database's pair rule


def predict(image_set: ImageSet, model: str = "default", method: str = "diffusion", samples: int = 1,
            device: str = "cpu", seed: int = 0, steps: int | None = None, matches: dict | None = None,
            guidance: str = "off") -> list[dict]:
    """Learned predictions (best first: model score, or energy when guided) for the processing copies:
    dicts with R, t world-to-camera OpenCV in the model's normalised world, K in processing pixels, rays,
    crop boxes. ``steps``: DDIM steps (None: DDPM to the model's stop step); ``matches`` {(i, j): (p, q)}
    in processing pixels guide it as ``GUIDANCE[guidance]`` says."""
    from PIL import Image

    from rayinit import models

    arrays = []
    for image in image_set:
        with Image.open(image.work) as img:
            arrays.append(np.asarray(img.convert("RGB")))
    mode = GUIDANCE[guidance]
    if mode["final"] is None and mode["sampler"] is None:
        matches = None
    return models.predict_cameras(arrays, boxes=image_set.boxes, model=model, method=method, samples=samples,
                                  device=device, seed=seed, steps=steps, matches=matches or None,
                                  guidance=mode["final"], sampler_guidance=mode["sampler"])


def learned_focals(conf: dict, image_set: ImageSet) -> tuple[np.ndarray | None, str]:
    """Per image the focal (work pixels) the fallback gives images SfM did not measure: the unguided
    prediction's cameras through ``align.choose_intrinsics`` without SfM (the EXIF focal, else the
    group's median predicted focal where plausible, else the prior), and the rules used ("predicted",
    "exif", "prior", joined by "+"); (None, "prior") where the model is missing or its prediction fails."""
    conf = {**confs["default"], **conf}
    try:
        prediction = predict(image_set, conf["model"], conf["method"], 1, conf["device"], conf["seed"],
                             conf["predict"]["steps"])[0]
    except (FileNotFoundError, RuntimeError) as err:
        log.info("[rays] no learned focal (%s): the priors' focal is held", err)
        return None, "prior"
    everything = np.ones(len(image_set), dtype=bool)
    K, _, how = align.choose_intrinsics({**align.confs["default"], **conf["align"]}, prediction, image_set,
                                        None, everything)
    return (K[:, 0, 0] + K[:, 1, 1]) / 2, "+".join(sorted(set(how)))


def is_guided(name: str) -> bool:
    """Whether ``--guidance name`` steers the prediction by the matches at all."""
    return any(value is not None for value in GUIDANCE[name].values())


def main(conf: dict, image_set: ImageSet, result: sfm.SfMResult | None, work: Path, report: dict,
         timings: dict) -> Starts:
    """The stage (module docstring): ``result`` the SfM stage's (None in ``--mode rays``); ``work`` the
    run's work folder; ``report`` and ``timings`` get this stage's records."""
    conf = {**confs["default"], **conf}
    matched = _matched(conf, image_set, result, work, timings)
    database = matched.database if matched is not None else None
    screening = matched.screening if matched is not None else dict(features.SCREENING)
    conf = {**conf, "guide": {**conf["guide"], "screening": screening}}  # guided support: the pairs' rule
    g = conf["guide"]
    guided = is_guided(conf["guidance"])
    pairs = guidance_matches(database, image_set, g["min_verified"], g["min_putative"], g["max_per_pair"],
                             conf["seed"]) if database is not None and guided else []
    registered = result.n_registered if result is not None else 0
    predictions = _predict(conf, image_set, pairs, registered, timings)
    matches = verified_matches(database, image_set, conf["sample_min_inliers"]) if database else []
    chosen, consistency = select_sample(predictions, matches)
    if pairs:  # guided: sorted by energy, the lowest first
        chosen = 0
    report["prediction"] = {"samples": len(predictions), "chosen": chosen, "steps": conf["predict"]["steps"],
                            "match_consistency_px": consistency,
                            "model_scores": [float(p["score"]) for p in predictions],
                            "verified_pairs": len(matches)}
    support = guided_support(predictions[chosen], pairs, image_set, g) if pairs else {}
    if pairs:
        report["prediction"]["guidance"] = {
            "name": conf["guidance"], "pairs": len(pairs), "verified_pairs": sum(p.verified for p in pairs),
            "matches": sum(map(len, pairs)), "energy": [p.get("energy") for p in predictions],
            **support_record(support, image_set)}
        log.info("[rays] guided sample %d of %d: energy %.3g; %d of %d images supported (>= %d matches and "
                 "%.0f %% of theirs within %.0f px)", chosen, len(predictions),
                 predictions[chosen].get("energy", np.nan), sum(s["supported"] for s in support.values()),
                 len(image_set), g["min_inliers"], 100 * g["min_share"], g["inlier_px"])
    elif len(predictions) > 1 and matches:
        log.info("[rays] sample %d of %d is the most consistent with the matches (median Sampson %.2f px)",
                 chosen, len(predictions), consistency[chosen])
    sfm_solution = result.solution if result is not None and registered >= 2 else None
    if result is not None and registered < 2:
        log.info("[rays] SfM registered no model: the learned prediction alone")
    solution = align.merge(conf["align"], predictions[chosen], image_set, sfm_solution)
    report["alignment"] = solution.info["merge"]["alignment"]
    starts = _starts(conf, predictions[chosen], solution, support, pairs, image_set, sfm_solution, report,
                     timings)
    return dataclasses.replace(starts, database=database, verified_pairs=len(matches), screening=screening)


def _matched(conf: dict, image_set: ImageSet, result: sfm.SfMResult | None, work: Path, timings: dict
             ) -> sfm.SfMResult | None:
    """The SfM stage's result (its matching database); without one (``--mode rays``) the features stage's,
    where the guidance, several samples or the refinement need matches (else None)."""
    if result is not None:
        return result
    guided = is_guided(conf["guidance"])
    if not (conf["refine"] or conf["samples"] > 1 or guided):
        return None
    log.info("[features] %s features, matching every pair (for guidance / refinement) ...",
             conf["matches"]["features"])
    t0 = time.perf_counter()
    matched = sfm.main(conf["matches"], image_set, work / "sfm", mapping=False)
    timings["features"] = time.perf_counter() - t0
    return matched


def _predict(conf: dict, image_set: ImageSet, pairs: list[PairMatches], registered: int, timings: dict
             ) -> list[dict]:
    """``predict`` with the run's conf, logged and timed; a missing model or a failed prediction as one
    line (``FileNotFoundError`` / ``PredictionFailed``)."""
    n, steps = len(image_set), conf["predict"]["steps"]
    samples, method = conf["samples"], conf["method"]
    log.info("[rays] predicting %d camera%s with model %s (%s%s, %d sample%s%s) ...", n, "s" if n > 1 else "",
             conf["model"], method, f", DDIM {steps} steps" if steps and method == "diffusion" else "",
             samples, "s" if samples > 1 else "",
             f", guided by {sum(map(len, pairs))} matches of {len(pairs)} pairs" if pairs else "")
    t0 = time.perf_counter()
    try:
        predictions = predict(image_set, conf["model"], method, samples, conf["device"], conf["seed"], steps,
                              by_pair(pairs), conf["guidance"])
    except FileNotFoundError as err:
        if registered:
            raise FileNotFoundError(f"SfM registered {registered} of {n} images; placing the others needs "
                                    f"the learned model: {err}. Use --mode sfm to keep only the registered "
                                    "images") from None
        raise
    except RuntimeError as err:
        raise PredictionFailed(f"the learned prediction failed: {err}") from None
    timings["predict"] = time.perf_counter() - t0
    return predictions


def _starts(conf: dict, prediction: dict, solution: Solution, support: dict, pairs: list[PairMatches],
            image_set: ImageSet, sfm_solution: Solution | None, report: dict, timings: dict) -> Starts:
    """The candidates of the module docstring (3.), in order, each with its support."""
    g, final = conf["guide"], GUIDANCE[conf["guidance"]]["final"]
    first = "guided" if pairs else "prediction"
    candidates, supports = {}, {}
    if "start" in prediction:
        before = {**prediction, **prediction["start"]}
        candidates["start"] = align.merge(conf["align"], before, image_set, sfm_solution)
        supports["start"] = {}
    candidates[first], supports[first] = solution, support
    if pairs and sfm_solution is not None and final is not None:
        supports[first] = anchored_guidance(solution, pairs, final, conf["seed"], report, image_set, g)
        report["prediction"]["guidance"] |= support_record(supports[first], image_set)
    if pairs and final is not None:
        t0 = time.perf_counter()
        chained = two_view_start(solution, pairs, final, conf["seed"], report)
        timings["two_view"] = time.perf_counter() - t0
        if chained is not None:
            candidates["two-view"] = chained
            supports["two-view"] = guided_support({"R": chained.R, "t": chained.t, "K": chained.K}, pairs,
                                                  image_set, g)
    return Starts(candidates, supports, pairs, None, 0)


def match_consistency(matches: list, R: np.ndarray, t: np.ndarray, K: np.ndarray) -> float:
    """World-to-camera OpenCV (R, t), K (work pixels) of all images -> the median over pairs of the median
    Sampson distance (px) of their verified matches (``matches.verified_matches``); inf without
    matches."""
    per_pair = []
    for i, j, x_i, x_j in matches:
        F = fundamental_matrix(K[i], R[i], t[i], K[j], R[j], t[j])
        if np.isfinite(F).all():
            per_pair.append(float(np.median(sampson_distances(F, x_i, x_j))))
    return float(np.median(per_pair)) if per_pair else float("inf")


def select_sample(predictions: list[dict], matches: list) -> tuple[int, list[float]]:
    """Predictions (dicts: world-to-camera OpenCV R, t; K in work pixels) -> the index of the one most
    consistent with the verified matches (lowest ``match_consistency``) and every sample's value.
    Without matches: 0 (the model's best)."""
    scores = [match_consistency(matches, p["R"], p["t"], p["K"]) for p in predictions]
    if not matches or not np.isfinite(scores).any():
        return 0, scores
    return int(np.argmin(scores)), scores


def two_view_start(solution: Solution, pairs: list[PairMatches], conf: str, seed: int, report: dict
                   ) -> Solution | None:
    """The cameras of ``solution`` (world-to-camera OpenCV, K in processing pixels) with the images of
    strong verified pairs re-posed by chaining the pairs' relative poses (``two_view``; the SfM-posed
    ones fixed), then the final guidance pass (``rayinit.guidance`` conf ``conf``); None where no pair is
    strong enough."""
    import torch

    from rayinit.guidance import refine_cameras

    rel = two_view.relative_poses(pairs, solution.K)
    fixed = np.array([s == "sfm" for s in solution.sources])
    R, t, placed = two_view.chain(rel, solution.R, solution.t, fixed)
    report["prediction"]["guidance"]["two_view"] = {"pairs": len(rel), "placed": int(placed.sum())}
    if not placed.any():
        return None
    out = refine_cameras(*(torch.as_tensor(x) for x in (R, t, solution.K)), by_pair(pairs), conf,
                         torch.Generator().manual_seed(int(seed)), fixed=fixed)
    log.info("[rays] %d images re-posed from the relative poses of %d strong pairs, guided: energy %.3g",
             int(placed.sum()), len(rel), float(out.energy))
    return dataclasses.replace(solution, R=out.R.numpy(), t=out.t.numpy(), info=dict(solution.info))


def anchored_guidance(solution: Solution, pairs: list[PairMatches], conf: str, seed: int, report: dict,
                      image_set: ImageSet, g: dict) -> dict[int, dict]:
    """The final guidance pass again in the SfM model's world (world-to-camera OpenCV, K in processing
    pixels), the SfM-posed cameras held fixed. A predicted camera takes the guided pose only where the
    matches then support it (``guided_support``): one whose matches are junk keeps the prediction.
    Changes ``solution`` in place; returns the support of the poses it keeps."""
    import torch

    from rayinit.guidance import refine_cameras

    fixed = np.array([s == "sfm" for s in solution.sources])
    cameras = (torch.as_tensor(x) for x in (solution.R, solution.t, solution.K))
    out = refine_cameras(*cameras, by_pair(pairs), conf, torch.Generator().manual_seed(int(seed)),
                         fixed=fixed)
    R, t = solution.R.copy(), solution.t.copy()
    free = ~fixed & solution.posed
    R[free], t[free] = out.R.numpy()[free], out.t.numpy()[free]
    support = guided_support({"R": R, "t": t, "K": solution.K}, pairs, image_set, g)
    take = [i for i in np.flatnonzero(free) if support.get(i, {}).get("supported")]
    solution.R[take], solution.t[take] = R[take], t[take]
    report["prediction"]["guidance"]["anchored"] = {
        "fixed": int(fixed.sum()), "energy": float(out.energy), "initial_energy": float(out.initial),
        "moved": [image_set[i].name for i in take]}
    log.info("[rays] guidance with the %d SfM-posed cameras fixed: energy %.3g -> %.3g; %d of %d predicted "
             "images take the guided pose (supported by the matches)", int(fixed.sum()), float(out.initial),
             float(out.energy), len(take), int(free.sum()))
    return guided_support({"R": solution.R, "t": solution.t, "K": solution.K}, pairs, image_set, g)


def support_record(support: dict[int, dict], image_set: ImageSet) -> dict:
    """The report's per-image name view of ``guided_support``: inlier counts and shares."""
    return {"inliers": {image_set[i].name: s["inliers"] for i, s in support.items()},
            "inlier_share": {image_set[i].name: s["share"] for i, s in support.items()}}


def pair_inliers(R: np.ndarray, t: np.ndarray, K: np.ndarray, pairs: list[PairMatches], inlier_px: float
                 ) -> list[int]:
    """World-to-camera OpenCV cameras R, t with K in processing pixels -> per guidance pair, its matches
    within ``inlier_px`` (Sampson, processing pixels) of their epipolar lines."""
    return [int(m.sum()) for m in pair_inlier_masks(R, t, K, pairs, inlier_px)]


def pair_inlier_masks(R: np.ndarray, t: np.ndarray, K: np.ndarray, pairs: list[PairMatches],
                      inlier_px: float) -> list[np.ndarray]:
    """``pair_inliers`` as a mask over each pair's matches (world-to-camera OpenCV R, t; K in processing
    pixels)."""
    out = []
    for p in pairs:
        F = fundamental_matrix(K[p.i], R[p.i], t[p.i], K[p.j], R[p.j], t[p.j])
        out.append(sampson_distances(F, p.points_i, p.points_j) < inlier_px if np.isfinite(F).all()
                   else np.zeros(len(p), dtype=bool))
    return out


def guided_support(prediction: dict, pairs: list[PairMatches], image_set: ImageSet, g: dict
                   ) -> dict[int, dict]:
    """World-to-camera OpenCV cameras (``prediction`` R, t; K in processing pixels) -> per image with
    guidance matches: its energy (``energy_per_image``), how many of its matches lie within
    ``inlier_px`` (Sampson, processing pixels) of the epipolar lines, and whether that is at least
    ``min_inliers`` and ``min_share`` of its matches (a pose the matches support). A pair's matches
    count only where chance would not put as many on the lines (``features.pair_verdict`` by the rule
    ``g["screening"]`` the pairs were screened with, at ``inlier_px``: matches bunched in a corner, a
    learned matcher on images that share nothing)."""
    inliers = dict.fromkeys(range(len(image_set)), 0)
    total = dict.fromkeys(range(len(image_set)), 0)
    seen = set()
    rule = {**g.get("screening", features.SCREENING), "threshold_px": g["inlier_px"]}
    for p, mask in zip(pairs, pair_inlier_masks(prediction["R"], prediction["t"], prediction["K"], pairs,
                                                g["inlier_px"]), strict=True):
        good = int(mask.sum())
        if good and features.pair_verdict(
                rule, len(p), good, "CALIBRATED", image_set[p.i].work_size, image_set[p.j].work_size,
                np.ptp(p.points_i[mask], 0), np.ptp(p.points_j[mask], 0), None) is not None:
            good = 0
        for i in (p.i, p.j):
            inliers[i] += good
            total[i] += len(p)
        seen |= {p.i, p.j}
    energy = prediction.get("energy_per_image")
    return {i: {"energy": None if energy is None else round(float(energy[i]), 4), "inliers": inliers[i],
                "share": round(inliers[i] / max(total[i], 1), 3),
                "supported": inliers[i] >= g["min_inliers"] and inliers[i] >= g["min_share"] * total[i]}
            for i in sorted(seen)}
