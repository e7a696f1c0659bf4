"""Stage 3: the learned fallback, for the images SfM did not pose (every image in ``--mode rays``).

Reads the image set (stage 1), the matching database and the SfM solution (stage 2, or None; in
``--mode rays`` the recipe runs the features alone where the matches are needed: ``needs_matches``).
Writes ``Starts`` (``rayinit.support``): the candidate solutions stage 4 refines and chooses from, each
with the matches' support of its predicted images, and the stage's record (report.json's "prediction"
and "alignment"; the seconds of "predict" and "two_view"). In order:

1. ``predict``: the cameras of the learned predictor ``method`` (``rayinit.predictors``) for every image
   (world-to-camera OpenCV in the model's normalised world, K in processing pixels), steered by the
   guidance matches (``rayinit.guidance``: an epipolar energy on the rays of every match, lowered by Adam
   steps of the cameras, as ``GUIDANCE[name]`` says); with several samples the one of lowest energy
   (guided) or the one most consistent with the verified matches (``select_sample``).
2. ``align.merge``: the prediction placed into the SfM model's world by a similarity fitted on the
   images both pose (no SfM: the prediction's own world).
3. The starts: "start", the chosen sample's cameras before the final guidance pass (where the matches
   favour nothing, the prediction stays as the model made it); "guided" (or "prediction" without
   matches), with partial SfM guided once more in the SfM world with the SfM cameras fixed
   (``anchored_guidance``: a predicted camera takes that pose only where the matches then support
   it); "two-view", the cameras chained from the strong verified pairs' own relative poses
   (``rayinit.two_view``), then the final guidance pass.

A predicted image is supported by the matches where at least ``min_inliers`` of its guidance matches,
and ``min_share`` of them, lie within ``inlier_px`` (Sampson, processing pixels) of the epipolar lines
of its cameras (``guided_support``).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from pathlib import Path

import numpy as np

from rayinit import predictors, two_view, verification
from rayinit.database import PairMatches, by_pair, guidance_matches, verified_matches
from rayinit.image_set import ImageSet
from rayinit.record import Record
from rayinit.solution import Solution
from rayinit.stages.fallback import align
from rayinit.support import GUIDE, STRONG_INLIERS, Starts, match_consistency, pair_inlier_masks

log = logging.getLogger("rayinit")

# --guidance NAME: the ``rayinit.guidance`` conf of the steps inside the sampler (after every x0
# prediction) and of the final pass on each sample, the predictor's settings of those names; None: not done
GUIDANCE = {"final": {"sampler": None, "final": "default"},
            "sampler": {"sampler": "sampler", "final": "default"},
            "off": {"sampler": None, "final": None}}
GUIDANCE_NAMES = tuple(GUIDANCE)

confs = {
    # predict: the predictor's own settings over its module's (``rayinit.predictors``; steps: DDIM steps)
    "default": {"predict": {"steps": 10}, "guide": GUIDE, "align": align.confs["default"],
                "model": "default", "method": "diffusion",
                "samples": 1, "device": "cpu", "seed": 0, "guidance": "final",
                # the verified matches that choose among several unguided samples: pairs with this many
                "sample_min_inliers": STRONG_INLIERS},
}


class PredictionFailed(ValueError):
    """The learned prediction raised (e.g. degenerate rays): the run stops with this one line."""


def predict(image_set: ImageSet, conf: dict, matches: dict | None = None) -> list[dict]:
    """Learned predictions (best first: model score, or energy when guided) for the processing copies:
    dicts with R, t world-to-camera OpenCV in the model's normalised world, K in processing pixels, rays,
    crop boxes. ``conf`` the stage's: the predictor ``method`` with its ``model``, ``samples``,
    ``device``, ``seed`` and ``predict`` settings; ``matches`` {(i, j): (p, q)} in processing pixels guide
    it as ``GUIDANCE[conf["guidance"]]`` says."""
    conf = {**confs["default"], **conf}
    settings = ({key: conf[key] for key in ("model", "samples", "device", "seed")} | conf["predict"]
                | GUIDANCE[conf["guidance"]])
    return predictors.predict(conf["method"], image_set.rgb_arrays(), image_set.boxes, settings,
                              (matches or None) if is_guided(conf["guidance"]) else None)


def learned_focals(conf: dict, image_set: ImageSet) -> tuple[np.ndarray | None, str]:
    """Per image the focal (work pixels) the fallback gives images SfM did not measure: the unguided
    prediction's cameras through ``align.choose_intrinsics`` without SfM (the EXIF focal, else the
    group's median predicted focal where plausible, else the prior), and the rules used ("predicted",
    "exif", "prior", joined by "+"); (None, "prior") where the model is missing or its prediction fails."""
    conf = {**confs["default"], **conf}
    try:
        prediction = predict(image_set, {**conf, "samples": 1})[0]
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


def main(conf: dict, image_set: ImageSet, sfm: Solution | None, database: Path | None,
         screening: dict | None) -> Starts:
    """The stage (module docstring): ``sfm`` the SfM stage's solution (None in ``--mode rays``),
    ``database`` the matching database (None: no matches), ``screening`` the rule its pairs were screened
    by (None: ``verification.SCREENING``)."""
    conf = {**confs["default"], **conf}
    screening = dict(verification.SCREENING) if screening is None else screening
    conf = {**conf, "guide": {**conf["guide"], "screening": screening}}  # guided support: the pairs' rule
    g = conf["guide"]
    guided = is_guided(conf["guidance"])
    pairs = guidance_matches(database, image_set, g["min_verified"], g["min_putative"], g["max_per_pair"],
                             conf["seed"]) if database is not None and guided else []
    registered = int(sfm.posed.sum()) if sfm is not None else 0
    t0 = time.perf_counter()
    predictions = _predict(conf, image_set, pairs, registered)
    timings = {"predict": time.perf_counter() - t0}
    matches = verified_matches(database, image_set, conf["sample_min_inliers"]) if database else []
    chosen, consistency = select_sample(predictions, matches)
    if pairs:  # guided: sorted by energy, the lowest first
        chosen = 0
    report = {"prediction": {"samples": len(predictions), "chosen": chosen, "steps": conf["predict"]["steps"],
                            "match_consistency_px": consistency,
                            "model_scores": [float(p["score"]) for p in predictions],
                            "verified_pairs": len(matches)}}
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
    sfm_solution = sfm if sfm is not None and registered >= 2 else None
    if sfm is not None and registered < 2:
        log.info("[rays] SfM registered no model: the learned prediction alone")
    solution = align.merge(conf["align"], predictions[chosen], image_set, sfm_solution)
    report["alignment"] = solution.info["merge"]["alignment"]
    starts, guidance, two_view_seconds = _starts(conf, predictions[chosen], solution, support, pairs,
                                                 image_set, sfm_solution)
    if guidance:
        report["prediction"]["guidance"] |= guidance
    if two_view_seconds is not None:
        timings["two_view"] = two_view_seconds
    return dataclasses.replace(starts, database=database, verified_pairs=len(matches), screening=screening,
                               guide=g, record=Record(report, timings))


def needs_matches(conf: dict) -> bool:
    """Whether the stage with ``conf`` reads matches where SfM gave none (``--mode rays``): for the
    guidance or several samples."""
    conf = {**confs["default"], **conf}
    return bool(conf["samples"] > 1 or is_guided(conf["guidance"]))


def _predict(conf: dict, image_set: ImageSet, pairs: list[PairMatches], registered: int) -> list[dict]:
    """``predict`` with the run's conf, logged; a missing model or a failed prediction as one
    line (``FileNotFoundError`` / ``PredictionFailed``)."""
    n, steps = len(image_set), conf["predict"]["steps"]
    samples, method = conf["samples"], conf["method"]
    log.info("[rays] predicting %d camera%s with model %s (%s%s, %d sample%s%s) ...", n, "s" if n > 1 else "",
             conf["model"], method, f", DDIM {steps} steps" if steps and method == "diffusion" else "",
             samples, "s" if samples > 1 else "",
             f", guided by {sum(map(len, pairs))} matches of {len(pairs)} pairs" if pairs else "")
    try:
        return predict(image_set, conf, by_pair(pairs))
    except FileNotFoundError as err:
        if registered:
            raise FileNotFoundError(f"SfM registered {registered} of {n} images; placing the others needs "
                                    f"the learned model: {err}. Use --mode sfm to keep only the registered "
                                    "images") from None
        raise
    except RuntimeError as err:
        raise PredictionFailed(f"the learned prediction failed: {err}") from None


def _starts(conf: dict, prediction: dict, solution: Solution, support: dict, pairs: list[PairMatches],
            image_set: ImageSet, sfm_solution: Solution | None) -> tuple[Starts, dict, float | None]:
    """The candidates of the module docstring (3.), in order, each with its support; the entries they add
    to the report's guidance record, and the seconds of the two-view start (None: not tried)."""
    g, final = conf["guide"], GUIDANCE[conf["guidance"]]["final"]
    first = "guided" if pairs else "prediction"
    candidates, supports, guidance, seconds = {}, {}, {}, None
    if "start" in prediction:
        before = {**prediction, **prediction["start"]}
        candidates["start"] = align.merge(conf["align"], before, image_set, sfm_solution)
        supports["start"] = {}
    candidates[first], supports[first] = solution, support
    if pairs and sfm_solution is not None and final is not None:
        supports[first], guidance["anchored"] = anchored_guidance(solution, pairs, final, conf["seed"],
                                                                  image_set, g)
        guidance |= support_record(supports[first], image_set)
    if pairs and final is not None:
        t0 = time.perf_counter()
        chained, guidance["two_view"] = two_view_start(solution, pairs, final, conf["seed"])
        seconds = time.perf_counter() - t0
        if chained is not None:
            candidates["two-view"] = chained
            supports["two-view"] = guided_support({"R": chained.R, "t": chained.t, "K": chained.K}, pairs,
                                                  image_set, g)
    return Starts(candidates, supports, pairs, None, 0), guidance, seconds


def select_sample(predictions: list[dict], matches: list) -> tuple[int, list[float]]:
    """Predictions (dicts: world-to-camera OpenCV R, t; K in work pixels) -> the index of the one most
    consistent with the verified matches (lowest ``match_consistency``) and every sample's value.
    Without matches: 0 (the model's best)."""
    scores = [match_consistency(matches, p["R"], p["t"], p["K"]) for p in predictions]
    if not matches or not np.isfinite(scores).any():
        return 0, scores
    return int(np.argmin(scores)), scores


def two_view_start(solution: Solution, pairs: list[PairMatches], conf: str, seed: int
                   ) -> tuple[Solution | None, dict]:
    """The cameras of ``solution`` (world-to-camera OpenCV, K in processing pixels) with the images of
    strong verified pairs re-posed by chaining the pairs' relative poses (``two_view``; the SfM-posed
    ones fixed), then the final guidance pass (``rayinit.guidance`` conf ``conf``); None where no pair is
    strong enough. With the report's record of it (pairs used, images placed)."""
    import torch

    from rayinit.guidance import refine_cameras

    rel = two_view.relative_poses(pairs, solution.K)
    fixed = np.array([s == "sfm" for s in solution.sources])
    R, t, placed = two_view.chain(rel, solution.R, solution.t, fixed)
    record = {"pairs": len(rel), "placed": int(placed.sum())}
    if not placed.any():
        return None, record
    out = refine_cameras(*(torch.as_tensor(x) for x in (R, t, solution.K)), by_pair(pairs), conf,
                         torch.Generator().manual_seed(int(seed)), fixed=fixed)
    log.info("[rays] %d images re-posed from the relative poses of %d strong pairs, guided: energy %.3g",
             int(placed.sum()), len(rel), float(out.energy))
    return dataclasses.replace(solution, R=out.R.numpy(), t=out.t.numpy(), info=dict(solution.info)), record


def anchored_guidance(solution: Solution, pairs: list[PairMatches], conf: str, seed: int,
                      image_set: ImageSet, g: dict) -> tuple[dict[int, dict], dict]:
    """The final guidance pass again in the SfM model's world (world-to-camera OpenCV, K in processing
    pixels), the SfM-posed cameras held fixed. A predicted camera takes the guided pose only where the
    matches then support it (``guided_support``): one whose matches are junk keeps the prediction.
    Changes ``solution`` in place; returns the support of the poses it keeps and the report's record of
    the pass."""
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
    record = {"fixed": int(fixed.sum()), "energy": float(out.energy), "initial_energy": float(out.initial),
              "moved": [image_set[i].name for i in take]}
    log.info("[rays] guidance with the %d SfM-posed cameras fixed: energy %.3g -> %.3g; %d of %d predicted "
             "images take the guided pose (supported by the matches)", int(fixed.sum()), float(out.initial),
             float(out.energy), len(take), int(free.sum()))
    return guided_support({"R": solution.R, "t": solution.t, "K": solution.K}, pairs, image_set, g), record


def support_record(support: dict[int, dict], image_set: ImageSet) -> dict:
    """The report's per-image name view of ``guided_support``: inlier counts and shares."""
    return {"inliers": {image_set[i].name: s["inliers"] for i, s in support.items()},
            "inlier_share": {image_set[i].name: s["share"] for i, s in support.items()}}


def guided_support(prediction: dict, pairs: list[PairMatches], image_set: ImageSet, g: dict
                   ) -> dict[int, dict]:
    """World-to-camera OpenCV cameras (``prediction`` R, t; K in processing pixels) -> per image with
    guidance matches: its energy (``energy_per_image``), how many of its matches lie within
    ``inlier_px`` (Sampson, processing pixels) of the epipolar lines, and whether that is at least
    ``min_inliers`` and ``min_share`` of its matches (a pose the matches support). A pair's matches
    count only where chance would not put as many on the lines (``verification.pair_verdict`` by the rule
    ``g["screening"]`` the pairs were screened with, at ``inlier_px``: matches bunched in a corner, a
    learned matcher on images that share nothing)."""
    inliers = dict.fromkeys(range(len(image_set)), 0)
    total = dict.fromkeys(range(len(image_set)), 0)
    seen = set()
    rule = {**g.get("screening", verification.SCREENING), "threshold_px": g["inlier_px"]}
    for p, mask in zip(pairs, pair_inlier_masks(prediction["R"], prediction["t"], prediction["K"], pairs,
                                                g["inlier_px"]), strict=True):
        good = int(mask.sum())
        if good and verification.pair_verdict(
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
