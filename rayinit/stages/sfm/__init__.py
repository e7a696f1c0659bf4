"""Stage 2: features and SfM: the local features and matches of the image pairs into the matching database
(``features``, this stage's helper: ``main`` runs it first, and a cascade's later passes between mappings),
then structure from motion with pycolmap on that database, every registered image checked (``checks``).

CPU only, ``num_threads`` threads (2 on the target machine), pycolmap logging quiet (errors only).
``features`` names the features conf (``rayinit.stages.sfm.features.confs``; default ``sift``). One camera per
camera group of the image set (``rayinit.stages.images.group_cameras``: images from one camera share
it in every mapper), model ``SIMPLE_RADIAL``, focal prior from the EXIF 35 mm equivalent of the input
file where rayinit's reader accepts it (also for rotated / downscaled processing copies), else COLMAP's
1.2 x the longer side, given to pycolmap explicitly. The largest model is kept; ``SfMResult.complete``
tells whether it holds every image (registered and passing the checks, intrinsics included).

Trust rule: every registered image is checked on its own evidence (``rayinit.stages.sfm.checks``, with the
thresholds of the features conf): an image that fails is treated as unregistered (COLMAP can register
from two-view geometry alone, or from a degenerate initial pair whose points were all filtered, e.g. a
static background behind a turntable); with fewer than two trusted images the model counts as failed.
Structure-less registration is off.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pycolmap

from rayinit import pairs, verification
from rayinit.database import guidance_matches, set_priors
from rayinit.image_set import ImageSet
from rayinit.record import Record
from rayinit.solution import Solution, solution_from_reconstruction
from rayinit.stages.sfm import checks as sfm_checks
from rayinit.stages.sfm import features
from rayinit.verification import set_option

log = logging.getLogger("rayinit")

# per image the focal (work pixels) a cascade's later pass holds where the first pass measured none, and
# its source; (None, ...) where it has none
HeldFocal = Callable[[ImageSet], tuple["np.ndarray | None", str]]

# Mapping strategies, each on the same database (features + two-view geometries). Option names are
# pycolmap's; a dotted name sets a nested option ("mapper.init_min_num_inliers").
_INCREMENTAL = {"min_model_size": 2, "structure_less_registration_fallback": False}
strategies = {
    # COLMAP's incremental mapper with its dense-video thresholds (only tiny models allowed)
    "incremental": {"mapper": "incremental", "options": dict(_INCREMENTAL)},
    # the same with thresholds for few views (pycolmap's defaults: min_num_matches 15, init_min_num_inliers
    # 100, abs_pose_min_num_inliers 30, init_min_tri_angle 16 deg; measured in BENCHMARKS section 4)
    "incremental_fewview": {"mapper": "incremental", "options": {
        **_INCREMENTAL, "min_num_matches": 10, "mapper.init_min_num_inliers": 15,
        "mapper.abs_pose_min_num_inliers": 12, "mapper.init_min_tri_angle": 4.0}},
    # GLOMAP: rotation averaging + global positioning
    "global": {"mapper": "global", "options": {"min_model_size": 2}},
    "global_fewview": {"mapper": "global", "options": {"min_model_size": 2, "min_num_matches": 10}},
}
# what ``--sfm auto`` tries, in order, while images are left out or fail the checks
AUTO_ORDER = ("incremental", "incremental_fewview", "global", "global_fewview")
STRATEGY_NAMES = ("auto", *strategies)

_BASE = {"camera_model": "SIMPLE_RADIAL", "num_threads": 2, "seed": 0,
         # two-view verification: 10 inliers keep the pairs few-view strategies need; the default
         # strategies still ignore pairs under their own min_num_matches (15)
         "two_view": {"min_num_inliers": 10},
         # checks: the rayinit.stages.sfm.checks conf (None: the one of the features conf,
         # sfm_checks.for_features)
         "strategy": "auto", "verify": True, "checks": None,
         # False: features and matches only (the database a learned prediction reads in --mode rays)
         "mapping": True,
         "max_image_size": 3200, "first_octave": -1, "features": "sift",
         # which pairs a learned matcher runs on (rayinit.pairs; SIFT matches every pair)
         "pairs": pairs.confs["default"]}
confs = {
    "default": {**_BASE, "max_num_features": 8192},
    "fast": {**_BASE, "max_num_features": 4096},
    # matches for refinement and guidance of a learned prediction (--mode rays): SIFT from the image's own
    # resolution (first octave 0: COLMAP's -1 first doubles the image). On 8 fox views (960 px): 26
    # verified pairs, 2383 inliers in 1.2 s (extraction + matching), against 26 pairs, 4549 inliers in
    # 5.0 s with the default
    "matches_only": {**_BASE, "max_num_features": 4096, "first_octave": 0, "mapping": False},
}


def colmap_alone(conf: dict) -> dict:
    """``conf`` turned into COLMAP alone: incremental mapping with COLMAP's two-view and mapper
    thresholds, every registered image kept (no checks, no trust rule)."""
    return {**conf, "strategy": "incremental", "verify": False, "two_view": {"min_num_inliers": 15}}


@dataclass
class SfMResult:
    """The database (features + verified matches), the largest model (None if SfM failed), and its
    solution (poses of the registered images, source "sfm"); from ``main``: the image set it posed (the
    input's, or that without its EXIF focal where the focal retry kept that run) and the stage's
    record."""

    database: Path
    reconstruction: pycolmap.Reconstruction | None
    solution: Solution
    n_models: int = 0
    timings: dict = field(default_factory=dict)
    strategy: str | None = None
    report: dict = field(default_factory=dict)
    screened: dict = field(default_factory=dict)  # ``verification.screen_pairs``: pairs not support
    screening: dict = field(default_factory=lambda: dict(verification.SCREENING))  # the rule they met
    cascade: list = field(default_factory=list)  # a cascade's later passes: features, images, pairs, posed
    first: dict | None = None  # a features conf's ``first`` try: its features, images posed, kept, seconds
    image_set: ImageSet | None = None
    record: Record = field(default_factory=Record)

    @property
    def n_registered(self) -> int:
        return int(self.solution.posed.sum())

    @property
    def complete(self) -> bool:
        return bool(self.solution.posed.all())


def check_strategy(strategy: str, mapped: bool = False) -> None:
    """ValueError naming the choices unless ``strategy`` is one of ``STRATEGY_NAMES`` (with ``mapped``: one
    that maps, not "auto"): the one check of ``--sfm`` and of the stage's conf."""
    if strategy not in (strategies if mapped else STRATEGY_NAMES):
        raise ValueError(f"unknown SfM strategy {strategy!r}: choose from {', '.join(STRATEGY_NAMES)}")


def mapper_options(strategy: str, conf: dict):
    """pycolmap pipeline options of a strategy (``strategies``) with the threads and seed of ``conf``."""
    check_strategy(strategy, mapped=True)
    spec = strategies[strategy]
    options = (pycolmap.IncrementalPipelineOptions() if spec["mapper"] == "incremental"
               else pycolmap.GlobalPipelineOptions())
    for target in (options, options.mapper):
        target.num_threads = conf["num_threads"]
        target.random_seed = conf["seed"]
    for key, value in spec["options"].items():
        set_option(options, key, value)
    if conf.get("fixed_intrinsics"):  # the cameras' priors held: no focal or distortion estimated
        prefix = "ba_" if spec["mapper"] == "incremental" else "mapper.bundle_adjustment."
        for name in ("refine_focal_length", "refine_extra_params"):
            set_option(options, prefix + name, False)
    return options


def reconstruct(conf: dict, image_set: ImageSet, database: str | os.PathLike, output: str | os.PathLike,
                strategy: str = "incremental") -> tuple[pycolmap.Reconstruction | None, int]:
    """One mapping strategy on the database -> (the model with the most registered images, or None if
    it has fewer than 2; the number of models). The database is not changed."""
    conf = {**confs["default"], **conf}
    options = mapper_options(strategy, conf)
    output = Path(output)
    shutil.rmtree(output, ignore_errors=True)
    output.mkdir(parents=True)
    pycolmap.set_random_seed(conf["seed"])
    if strategies[strategy]["mapper"] == "incremental":  # a progress bar of the images registered
        from tqdm import tqdm

        with tqdm(total=len(image_set), desc=f"mapping ({strategy})", unit="img", disable=None,
                  leave=False) as bar:
            def step(k: int) -> None:
                bar.update(min(k, bar.total - bar.n))

            models = pycolmap.incremental_mapping(database, image_set.work_dir, output, options,
                                                  initial_image_pair_callback=lambda: step(2),
                                                  next_image_callback=lambda: step(1))
    else:
        models = pycolmap.global_mapping(database, image_set.work_dir, output, options)
    if not models:
        return None, 0
    best = max(models.values(), key=lambda r: r.num_reg_images())
    return (best if best.num_reg_images() >= 2 else None), len(models)


def main(conf: dict, image_set: ImageSet, work_dir: str | os.PathLike, held_focal: HeldFocal | None = None
         ) -> SfMResult:
    """The stage: features and matches of ``image_set`` in ``work_dir`` (``match``), then, with
    ``conf["mapping"]``, SfM with ``conf["strategy"]`` (a name in ``strategies``, or "auto": the checked
    choice of ``sfm_checks``), the focal retry and a cascade conf's later passes (``focal_retry``;
    ``held_focal`` as ``later_passes`` says). Its record: report.json's "sfm" and "warnings" and the
    stage's seconds, "sfm" (without mapping: the seconds, "features", only)."""
    conf = {**confs["default"], **conf}
    check_strategy(conf["strategy"])
    t0 = time.perf_counter()
    if not conf["mapping"]:
        result = match(conf, image_set, work_dir)
        return dataclasses.replace(result, record=Record(timings={"features": time.perf_counter() - t0}))
    chosen_set, result, prior = focal_retry(conf, image_set, Path(work_dir), held_focal)
    seconds = time.perf_counter() - t0
    report = {"sfm": report_record(result, prior, seconds, len(chosen_set)),
              "warnings": verification.screening_warnings(result.screened)}
    return dataclasses.replace(result, image_set=chosen_set, record=Record(report, {"sfm": seconds}))


def match(conf: dict, image_set: ImageSet, work_dir: str | os.PathLike) -> SfMResult:
    """Features and matches of ``image_set`` into ``work_dir / "database.db"`` (``features.main``), its
    pairs screened: the result without a model."""
    conf = {**confs["default"], **conf}
    work_dir = Path(work_dir)
    work_dir.mkdir(parents=True, exist_ok=True)
    database = work_dir / "database.db"
    database.unlink(missing_ok=True)
    steps = features.main(conf, image_set, database)
    t0 = time.perf_counter()
    rule = features.screening_rule(conf["features"])
    screened = verification.screen_pairs(database, image_set, rule)
    # "features" extraction, "matching" (SIFT: with verification), "verification" (learned features)
    timings = {"features": steps.pop("extraction"), **steps, "screening": time.perf_counter() - t0}
    return SfMResult(database, None, Solution.empty(len(image_set)), 0, timings, screened=screened,
                     screening=rule, image_set=image_set)


def from_workspace(conf: dict, image_set: ImageSet, workspace: str | os.PathLike, work_dir: str | os.PathLike
                   ) -> SfMResult:
    """The stage's result from a COLMAP workspace's own features, matches and model (WORKSPACE/database.db,
    images/, sparse/N or sparse): the database copied into ``work_dir`` (the workspace is only read), its
    pairs screened as this stage screens its own (SIFT's rule, whatever made them), the model with the
    most registered images, or incremental mapping of the database where there is none (``reconstruct``).
    No checks: COLMAP's registered images are kept as they are. Its record: "warnings" and the "sfm"
    record's "pairs_not_support"."""
    workspace, work_dir = Path(workspace), Path(work_dir)
    work_dir.mkdir(parents=True, exist_ok=True)
    database = work_dir / "database.db"
    shutil.copyfile(workspace / "database.db", database)
    screened = verification.screen_pairs(database, image_set)
    rec = largest_model(workspace)
    if rec is None:
        rec, _ = reconstruct(conf, image_set, database, work_dir / "mapping")
    posed = Solution.empty(len(image_set)) if rec is None else solution_from_reconstruction(rec, image_set)
    report = {"warnings": verification.screening_warnings(screened), "sfm": {"pairs_not_support": screened}}
    return SfMResult(database, rec, posed, screened=screened, image_set=image_set, record=Record(report))


def largest_model(workspace: Path) -> pycolmap.Reconstruction | None:
    """The model with the most registered images under WORKSPACE/sparse (sparse/N or sparse itself)."""
    folders = [p for p in sorted((workspace / "sparse").glob("*")) if (p / "images.bin").is_file()
               or (p / "images.txt").is_file()]
    if (workspace / "sparse" / "images.bin").is_file():
        folders.append(workspace / "sparse")
    models = [pycolmap.Reconstruction(str(p)) for p in folders]
    return max(models, key=lambda r: r.num_reg_images(), default=None)


CASCADE_AGREEMENT = {"rotation_deg": 10.0, "focal_ratio": 0.10}


def cascade_disagreement(before: SfMResult, after: SfMResult) -> str | None:
    """Why a later pass's model ``after`` may not replace ``before`` (None where it may): it must pose
    more images, keep every image ``before`` posed, with relative rotations within ``rotation_deg`` of
    before's (median over the other images) and focal lengths within ``focal_ratio``: a stronger
    matcher adds images, it does not overturn what the checked first model found."""
    kept = np.flatnonzero(before.solution.posed)
    if after.n_registered <= before.n_registered:
        return f"it poses {after.n_registered} images, not more than {before.n_registered}"
    if not after.solution.posed[kept].all():
        return "it leaves out images the model before it posed"
    if len(kept) >= 2:
        rot_before = {int(i): before.solution.R[i] for i in kept}
        rot_after = {int(i): after.solution.R[i] for i in kept}
        worst = max(sfm_checks.agreement(rot_before, rot_after).values())
        if worst > CASCADE_AGREEMENT["rotation_deg"]:
            return f"its relative rotations of the images posed before differ by up to {worst:.1f} deg"
    if len(kept):
        ratio = after.solution.K[kept, 0, 0] / before.solution.K[kept, 0, 0]
        if np.abs(ratio - 1).max() > CASCADE_AGREEMENT["focal_ratio"]:
            return f"it changes their focal lengths by up to {100 * np.abs(ratio - 1).max():.0f} %"
    return None


def map_and_cascade(conf: dict, image_set: ImageSet, database: Path, work_dir: Path,
                    steps: dict | None = None, screened: dict | None = None,
                    held_focal: HeldFocal | None = None, cascade: bool = True) -> SfMResult:
    """``map_database`` with the features' screening record, then (with ``cascade``)
    ``later_passes``."""
    result = dataclasses.replace(map_database(conf, image_set, database, work_dir, steps),
                                 screened=screened or {}, screening=features.screening_rule(conf["features"]))
    return later_passes(conf, image_set, result, work_dir, held_focal) if cascade else result


def later_passes(conf: dict, image_set: ImageSet, result: SfMResult, work_dir: Path,
                 held_focal: HeldFocal | None = None) -> SfMResult:
    """For a cascade features conf (``features.confs``' "then"), each later pass while images are left out
    of ``result`` (unregistered or failing the checks): the stronger matcher on their pairs
    (``features.cascade_pairs``) added to ``result``'s database, screened, and mapping with the checks
    again in ``work_dir / NAME``; its model replaces the one before only where it agrees with it
    (``cascade_disagreement``). Where the pass before posed fewer than two images no geometry measured
    the focal: the later pass holds the cameras' intrinsics (``fixed_intrinsics``) at
    ``held_focal(image_set)`` (per image, work pixels, and its source: the learned prediction's, as the
    fallback would place them) where given, else at the priors."""
    conf = {**confs["default"], **conf}
    database, rule = result.database, features.screening_rule(conf["features"])
    timings, passes, screened = dict(result.timings), [], result.screened
    for name in features.spec(conf["features"]).get("then", ()):
        left = [int(i) for i in np.flatnonzero(~result.solution.posed)]
        if not left:
            break
        chosen = features.cascade_pairs(conf, database, image_set, left)
        fixed = result.n_registered < 2
        held = _hold_focal(database, image_set, held_focal) if fixed else None
        log.info("[sfm] %d of %d image(s) not posed: %s on their %d pair(s), then mapping again ...",
                 len(left), len(image_set), name, len(chosen))
        t0 = time.perf_counter()
        steps = features.stronger_pass(name, conf, image_set, database, chosen)
        screened = verification.screen_pairs(database, image_set, rule)
        # a later model's own focal on a few views, matched by a second matcher, was 16-39 % off where
        # the fallback's learned focal was within 10 % (BENCHMARKS.md section 13)
        later = map_database({**conf, "fixed_intrinsics": fixed}, image_set, database, work_dir / name)
        # the first pass's steps keep their keys; a later pass's are suffixed with its name
        timings |= {f"{key}_{name}": value for key, value in steps.items()}
        timings[f"mapping_{name}"] = later.timings["mapping"]
        why = cascade_disagreement(result, later)
        if why:
            log.info("[sfm] %s: the model after %s is not kept (%s)", conf["features"], name, why)
        else:
            result = later
        passes.append({"features": name, "images": [image_set[i].name for i in left], "pairs": len(chosen),
                       "posed": result.n_registered, "fixed_intrinsics": fixed, "held_focal": held,
                       "kept": not why, "not_kept_because": why or None,
                       "seconds": round(time.perf_counter() - t0, 3)})
    return dataclasses.replace(result, timings=timings, screened=screened, screening=rule, cascade=passes)


def _hold_focal(database: Path, image_set: ImageSet, held_focal: HeldFocal | None) -> str:
    """The database's cameras set to ``held_focal``'s focals (where given and it gives them) or to the
    priors; returns the source of the focal held ("prior" or held_focal's)."""
    focals, source = held_focal(image_set) if held_focal is not None else (None, "prior")
    if focals is None:
        focals, source = np.array([im.prior_focal for im in image_set]), "prior"
    # marked as known focals either way: the global mapper re-estimates a focal without a prior (its view
    # graph calibration) even where bundle adjustment holds it
    set_priors(database, image_set, focals)
    log.info("[sfm] the later pass holds each camera's focal at the %s one (%s px)", source,
             ", ".join(f"{f:.0f}" for f in dict.fromkeys(np.round(focals))))
    return source


def map_database(conf: dict, image_set: ImageSet, database: Path, work_dir: Path,
                 steps: dict | None = None) -> SfMResult:
    """The mapping half of ``main`` on an existing database (features and matches done; ``steps``: the
    seconds of those steps, the result's timings before mapping's)."""
    conf = {**confs["default"], **conf}
    timings = dict(steps or {})
    names = AUTO_ORDER if conf["strategy"] == "auto" else (conf["strategy"],)
    candidates: list[sfm_checks.Candidate] = []
    named = features.spec(conf["features"]).get("checks", "default")
    checks = conf["checks"] or sfm_checks.for_features(named)
    t0 = time.perf_counter()
    pairs = None
    if conf["verify"]:  # the verified pairs, for the checks' two-view evidence
        pairs = [p for p in guidance_matches(database, image_set) if p.verified]
    timings["checks"] = time.perf_counter() - t0
    for name in names:
        t0 = time.perf_counter()
        rec, n_models = reconstruct(conf, image_set, database, work_dir / name, name)
        seconds = time.perf_counter() - t0
        timings[f"mapping_{name}"] = seconds
        candidates.append(sfm_checks.Candidate(name, rec, n_models, seconds))
        t0 = time.perf_counter()
        if conf["verify"]:
            choice = sfm_checks.choose(checks, candidates, image_set, pairs)
        else:
            choice = sfm_checks.unchecked(candidates[-1], image_set)
        timings["checks"] += time.perf_counter() - t0
        if choice.complete:  # auto tries the next strategy only while images are left out
            break
    timings["mapping"] = sum(c.seconds for c in candidates)
    result = SfMResult(database, choice.reconstruction, choice.solution, choice.n_models, timings,
                       strategy=choice.strategy, report=choice.report)
    for name in result.solution.info.get("sfm_untrusted", []):
        log.info("[sfm] %s failed the checks: left to the learned fallback", name)
    return result


def focal_retry(conf: dict, image_set: ImageSet, work_dir: Path, held_focal: HeldFocal | None = None
                ) -> tuple[ImageSet, SfMResult, dict]:
    """Features, matches and SfM in ``work_dir``, logged. Where images carry an EXIF focal and SfM with that
    prior leaves any image out (no model, images unregistered or failing the checks, a focal far from its
    prior among them), SfM once more without it (COLMAP's 1.2 x the longer side) on the same features and
    matches, verified again under the new priors: a wrong EXIF focal (a 77 mm "35 mm equivalent" of a 26 mm
    lens) otherwise poses few images, and wrongly. The run with more images passing the checks is kept (ties:
    the EXIF one), and with it its image set (the later stages use the same prior). Returns the image set, the
    result and the report's ``focal_prior`` record: the prior "used", and each try's count. A cascade's later
    passes (``later_passes``, ``held_focal`` as there) run once, on the kept run. A features conf with a
    ``first`` conf (``features.confs``) runs that first (in ``work_dir / "first"``, with its own retry) and
    keeps it where it poses every image and passes the checks."""
    first = features.spec(conf["features"]).get("first")
    if first is not None:
        t0 = time.perf_counter()
        tried_set, tried, record = focal_retry({**conf, "features": first}, image_set, work_dir / "first")
        seconds = round(time.perf_counter() - t0, 3)
        attempt = {"features": first, "posed": tried.n_registered, "kept": tried.complete, "seconds": seconds}
        if tried.complete:
            log.info("[sfm] %s posed every image and passed the checks: kept, no learned matcher needed",
                     first)
            return tried_set, dataclasses.replace(tried, first=attempt), record
        log.info("[sfm] %s posed %d of %d image(s) that pass the checks: not kept; %s's learned matchers "
                 "from a new database ...", first, tried.n_registered, len(image_set), conf["features"])
        chosen_set, chosen, record = _focal_retry(conf, image_set, work_dir, held_focal)
        timings = {**chosen.timings, f"first_{first}": seconds}
        return chosen_set, dataclasses.replace(chosen, first=attempt, timings=timings), record
    return _focal_retry(conf, image_set, work_dir, held_focal)


def _focal_retry(conf: dict, image_set: ImageSet, work_dir: Path, held_focal: HeldFocal | None = None
                 ) -> tuple[ImageSet, SfMResult, dict]:
    """``focal_retry`` for one features conf (its ``first`` not tried)."""
    log.info("[sfm] %s features, matching every pair, mapping (strategy %s) ...", conf["features"],
             conf["strategy"])
    matched = match(conf, image_set, work_dir)
    result = map_and_cascade(conf, image_set, matched.database, work_dir, matched.timings, matched.screened,
                             cascade=False)
    if not any(im.focal_35mm for im in image_set):
        return image_set, later_passes(conf, image_set, result, work_dir, held_focal), {"used": "default"}
    if result.complete:
        return image_set, result, {"used": "exif"}
    plain = dataclasses.replace(image_set, images=[dataclasses.replace(im, focal_35mm=None)
                                                   for im in image_set])
    log.info("[sfm] with the EXIF focal prior %d of %d image(s) posed: once more without it (1.2 x the "
             "longer side) ...", result.n_registered, len(image_set))
    folder = work_dir / "no_exif"
    folder.mkdir(parents=True, exist_ok=True)
    database = folder / "database.db"
    shutil.copyfile(result.database, database)
    t0 = time.perf_counter()
    set_priors(database, plain)
    verification.verify({**confs["default"], **conf}, database)
    screened = verification.screen_pairs(database, plain, result.screening, quiet=True)
    timings = {**result.timings, "verification_no_exif": time.perf_counter() - t0}
    retry = dataclasses.replace(map_database(conf, plain, database, folder, timings), screened=screened,
                                screening=result.screening)
    better = retry.n_registered > result.n_registered
    record = {"used": "default" if better else "exif", "retried": True,
              "posed_with_exif": result.n_registered, "posed_without_exif": retry.n_registered}
    log.info("[sfm] focal prior: %s (posed %d of %d with the EXIF focal, %d without)",
             "COLMAP's default, 1.2 x the longer side (the EXIF focal is ignored)" if better else "EXIF",
             result.n_registered, len(image_set), retry.n_registered)
    # a cascade's later passes after the prior is settled: on the first pass's matches of the kept run
    chosen_set, chosen, folder = (plain, retry, folder) if better else (image_set, result, work_dir)
    return chosen_set, later_passes(conf, chosen_set, chosen, folder, held_focal), record


def report_record(result: SfMResult, prior: dict, seconds: float, n: int) -> dict:
    """The report's "sfm" record of a run (logged as one line): registered images, models, the strategy
    kept, timings, every candidate's counts and the focal prior used."""
    candidates = result.report.get("candidates", [])
    tried = ", ".join(f"{c['strategy']} {c.get('passed', c['registered'])}/{n}" for c in candidates)
    log.info("[sfm] posed %d of %d images (%s) in %.1f s", result.n_registered, n, tried or "-", seconds)
    return {"registered": result.n_registered, "models": result.n_models, "strategy": result.strategy,
            "timings": result.timings, "candidates": candidates, "focal_prior": prior,
            "pairs_not_support": result.screened, "cascade": result.cascade,
            "first": result.first}
