"""``rayinit benchmark``: the paper's evaluation protocol for every pose initialiser on the same draws.

Protocol (the CO3D protocol of "Cameras as Rays", ICLR 2024): for every scene, every N in ``n_views``
and draw d < ``draws``, N views are drawn by a generator seeded with (seed, scene index, N, d); each
method poses those N images;
rotation accuracy @5/15/30 deg over all ordered pairs (relative rotations R_j R_i^T), camera-centre
accuracy @0.05/0.1/0.2 of the scene scale after the optimal similarity, and both AUCs
(``rayinit.metrics.evaluate_cameras``). An image a method leaves without a pose counts as a failure in
every pair it is in and as a centre failure (as the paper counts COLMAP). Per draw also: whether every
image got a pose, seconds, and the focal it wrote per posed image against the true one (|f / f_true - 1|,
f the mean of fx and fy: ``focal_errors``; ``focal@5``, ``focal@10`` the shares within 5 % and 10 %).

Methods (``[LABEL=]KIND[+GUIDANCE][:FEATURES][@MODEL]``; MODEL is anything ``rayinit.load_model``
takes; FEATURES a ``rayinit.stages.sfm.features`` conf for the kinds that match images: colmap, sfm, auto,
rays):
  NAME        a learned camera predictor of ``rayinit.predictors`` (listed at the end) with its default
              settings (ray diffusion: the deterministic DDPM to the model's stop step); default model
              the shipped one trained for it
  rt          the R+T regression baseline: the regression predictor on the model "default_rt"
  colmap      COLMAP alone: pycolmap SIFT, exhaustive matching, incremental mapping with COLMAP's
              default thresholds (two-view verification included), largest model, no checks; images
              it does not register are failures. It runs on rayinit's database, so images share
              cameras as ``rayinit run --camera auto`` groups them
  sfm         the SfM stage of ``rayinit run`` with the strategy given as MODEL (``sfm@global``;
              default ``auto``): a named strategy as it is (no checks), ``auto`` the checked choice
              (``rayinit.stages.sfm.checks``); images left without a pose are failures. All SfM methods of a
              draw share one feature extraction (and one matching per verification setting); their
              seconds still count the features and matching they use
  auto        the whole ``rayinit run`` pipeline (SfM first, learned fallback with MODEL, alignment,
              bundle-adjustment refinement), read back from the transforms.json it writes
  rays        the same pipeline in ``--mode rays`` (the learned prediction, refined on the matches)
  exact       synthetic scenes only: the learned prediction with the run's sampler (DDIM), guided by
              exact correspondences from the rendered depth (``rayinit.data.correspondences``): the
              sampler without the matcher
  +GUIDANCE   after auto, rays or exact: ``rayinit run --guidance GUIDANCE`` (final, sampler or off),
              e.g. ``rays+off``; without it the run's default
  :FEATURES   after colmap, sfm, auto or rays: the features and matcher (``rayinit run --features``),
              e.g. ``colmap:xfeat-lighterglue`` (COLMAP's mapper on learned matches, as hloc does) or
              ``auto:xfeat-mnn``; without it ``sift`` for colmap and sfm, the run's default for auto
              and rays
  constant    the no-information answer: one rotation and one centre for every image (its rotation
              scores are those of "all relative rotations are identity"; its centres all land on the
              true centroid; its focal is COLMAP's default prior, 1.2 x the longer side). A model below
              it has learned nothing usable
The learned methods see the object boxes from the scene's masks (``masks/``) where it has them, else
centre crops, exactly as ``rayinit run --masks`` does.

Scenes: the held-out synthetic split (``rayinit.validation``'s seeds, rendered once into ``--cache``),
scene folders with known cameras (transforms.json, COLMAP, LLFF, cameras.json), and the validation
scenes of a split file (``configs/splits``). Outputs in ``--output``: ``draws.jsonl`` (one record per
draw and method, appended as they finish: ``--resume`` continues from it), then ``results.json``,
``results.md``, ``accuracy_vs_n.png`` and ``auc_curves.png`` (``rayinit.benchmark_report``).
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import json
import os
import platform
import shutil
import sys
import tempfile
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rayinit import predictors

REPO = Path(__file__).resolve().parents[1]
RT = "regression"  # the predictor of the R+T baseline (kind "rt"; its model predicts cameras directly)
KINDS = (*predictors.NAMES, "rt", "colmap", "sfm", "auto", "rays", "exact", "constant")
DEFAULT_MODELS = {**{name: predictors.module(name).confs["default"]["model"] for name in predictors.NAMES},
                  "rt": "default_rt", "auto": "default", "rays": "default", "exact": "default", "sfm": "auto"}
LABELS = {**{name: predictors.module(name).LABEL for name in predictors.NAMES}, "rt": "R+T regression",
          "colmap": "COLMAP (SIFT)", "sfm": "SfM", "auto": "rayinit run (auto)", "rays": "rayinit run (rays)",
          "exact": "ray diffusion, exact matches",
          "constant": "no-information baseline"}
# the SfM strategies and the whole pipeline against COLMAP alone (issue: sparse-view SfM)
SFM_METHODS = ["colmap", "sfm@incremental_fewview", "sfm@global", "sfm@global_fewview", "sfm@auto", "auto",
               "constant"]

# match guidance on and off in both pipeline modes (issue: match-guided sampling)
GUIDED_METHODS = ["rays+off", "rays", "rays+sampler", "auto+off", "auto", "colmap", "constant"]
PIPELINE_KINDS = ("auto", "rays")  # methods that run the whole ``rayinit run`` pipeline in that mode
GUIDED_KINDS = (*PIPELINE_KINDS, "exact")  # methods that take +GUIDANCE
MATCHING_KINDS = ("colmap", "sfm", *PIPELINE_KINDS)  # methods that take :FEATURES
# learned features against SIFT, for COLMAP alone, the checked SfM stage and the whole pipeline
FEATURE_METHODS = ["colmap", "colmap:xfeat-mnn", "colmap:xfeat-lighterglue", "auto:sift", "auto:xfeat-mnn",
                   "auto:xfeat-lighterglue", "constant"]
ALL_METHODS = (*predictors.NAMES, "rt", "colmap", "auto", "constant")
confs = {
    # the paper's protocol on the held-out synthetic split and the two real scenes of shared/data
    "full": {"synthetic": {"scenes": 10, "seed": 0, "views": 8, "size": 224},
             "scenes": ["../shared/data/fox", "../shared/data/ethiopian_head"], "split": None,
             "n_views": [2, 3, 4, 5, 6, 7, 8], "draws": 5, "seed": 0,
             "methods": list(ALL_METHODS), "run_conf": "default", "sfm_threads": None},
    # a rerunnable check: 10 synthetic scenes, N in {3, 8}, 2 draws (under 10 minutes on 2 CPU cores)
    "quick": {"synthetic": {"scenes": 10, "seed": 0, "views": 8, "size": 224}, "scenes": [], "split": None,
              "n_views": [3, 8], "draws": 2, "seed": 0,
              "methods": list(ALL_METHODS), "run_conf": "default", "sfm_threads": None},
    # the real validation scenes of configs/splits/train_real.json (issue: real photos in training)
    "real_val": {"synthetic": None, "scenes": [], "split": "train_real", "n_views": [3, 5, 8], "draws": 5,
                 "seed": 0, "methods": ["diffusion", "colmap", "auto", "constant"], "run_conf": "default",
                 "sfm_threads": None},
    # the learned prior against the no-information answer: held-out synthetic split + real validation split
    "prior": {"synthetic": {"scenes": 10, "seed": 0, "views": 8, "size": 224}, "scenes": [],
              "split": "train_real", "n_views": [3, 5, 8], "draws": 3, "seed": 0,
              "methods": ["diffusion", "constant"], "run_conf": "default", "sfm_threads": None},
    # the SfM strategies on the real validation split (one SfM thread: reruns give the same numbers)
    "sfm_real_val": {"synthetic": None, "scenes": [], "split": "train_real", "n_views": [3, 5, 8],
                     "draws": 5, "seed": 0, "methods": SFM_METHODS, "run_conf": "default", "sfm_threads": 1},
    # match guidance of the learned prediction (rayinit run --guidance) in both pipeline modes, beside
    # COLMAP alone and the no-information answer, on the real validation split (one SfM thread)
    "guided_real_val": {"synthetic": None, "scenes": [], "split": "train_real", "n_views": [3, 5, 8],
                        "draws": 3, "seed": 0, "methods": GUIDED_METHODS, "run_conf": "default",
                        "sfm_threads": 1},
    # the same on fox, ethiopian_head and the synthetic split rendered at 512 px (SIFT finds features)
    "guided_other": {"synthetic": {"scenes": 10, "seed": 0, "views": 8, "size": 512},
                     "scenes": ["../shared/data/fox", "../shared/data/ethiopian_head"], "split": None,
                     "n_views": [3, 5, 8], "draws": 2, "seed": 0, "methods": GUIDED_METHODS,
                     "run_conf": "default", "sfm_threads": 1},
    # the guided sampler on exact correspondences (rendered depth) of the held-out synthetic split
    "guided_exact": {"synthetic": {"scenes": 10, "seed": 0, "views": 8, "size": 224}, "scenes": [],
                     "split": None, "n_views": [3, 5, 8], "draws": 3, "seed": 0,
                     "methods": ["exact+off", "exact", "exact+sampler", "constant"], "run_conf": "default",
                     "sfm_threads": 1},
    # the same methods on fox, ethiopian_head and the synthetic split rendered at 512 px
    # learned features against SIFT (issue: learned matching), COLMAP alone and the whole pipeline, on
    # the real validation split and on fox, ethiopian_head and the 512-px synthetic split (one SfM thread)
    "features_real_val": {"synthetic": None, "scenes": [], "split": "train_real", "n_views": [3, 5, 8],
                          "draws": 3, "seed": 0, "methods": FEATURE_METHODS, "run_conf": "default",
                          "sfm_threads": 1},
    "features_other": {"synthetic": {"scenes": 10, "seed": 0, "views": 8, "size": 512},
                       "scenes": ["../shared/data/fox", "../shared/data/ethiopian_head"], "split": None,
                       "n_views": [3, 5, 8], "draws": 2, "seed": 0, "methods": FEATURE_METHODS,
                       "run_conf": "default", "sfm_threads": 1},
    "sfm_other": {"synthetic": {"scenes": 10, "seed": 0, "views": 8, "size": 512},
                  "scenes": ["../shared/data/fox", "../shared/data/ethiopian_head"], "split": None,
                  "n_views": [3, 5, 8], "draws": 3, "seed": 0, "methods": SFM_METHODS, "run_conf": "default",
                  "sfm_threads": 1},
}


@dataclass
class Method:
    """One method of the benchmark: ``label`` (table row), ``kind`` (KINDS), ``model`` (learned kinds and
    auto), or ``func`` (Python API only: ``func(image_set, work_dir) -> (R, t, valid)``)."""

    label: str
    kind: str
    model: str | None = None
    func: Callable | None = None
    guidance: str | None = None  # pipeline kinds: ``rayinit run --guidance``; None: the run's default
    features: str | None = None  # matching kinds: ``rayinit run --features``; None: sift / the run's default


def parse_method(spec: str | Method) -> Method:
    """``[LABEL=]KIND[+GUIDANCE][:FEATURES][@MODEL]`` -> Method (e.g.
    ``mixed=diffusion@runs/mixed_cpu/latest``, ``rays+off``: the pipeline in --mode rays without match
    guidance, ``colmap:xfeat-lighterglue``: COLMAP's mapper on XFeat + LighterGlue matches)."""
    if isinstance(spec, Method):
        return spec
    label, _, rest = spec.rpartition("=")
    kind, _, model = rest.partition("@")
    kind, _, features = kind.partition(":")
    kind, _, guidance = kind.partition("+")
    if features:
        from rayinit.stages.sfm.features import NAMES

        if kind not in MATCHING_KINDS:
            raise ValueError(f"method {spec!r}: only {', '.join(MATCHING_KINDS)} take :FEATURES")
        if features not in NAMES:
            raise ValueError(f"method {spec!r}: unknown features {features!r} ({', '.join(NAMES)})")
    if guidance:
        from rayinit.run import GUIDANCE_NAMES

        if kind not in GUIDED_KINDS:
            raise ValueError(f"method {spec!r}: only {', '.join(GUIDED_KINDS)} take +GUIDANCE")
        if guidance not in GUIDANCE_NAMES:
            raise ValueError(f"method {spec!r}: unknown guidance {guidance!r} ({', '.join(GUIDANCE_NAMES)})")
    if kind not in KINDS:
        raise ValueError(f"unknown method {kind!r} in {spec!r}: choose from {', '.join(KINDS)}")
    if model and kind in ("colmap", "constant"):
        raise ValueError(f"method {spec!r}: {kind} takes no model")
    model = model or DEFAULT_MODELS.get(kind)
    if kind == "sfm":
        from rayinit.stages.sfm import STRATEGY_NAMES

        if model not in STRATEGY_NAMES:
            raise ValueError(f"method {spec!r}: unknown SfM strategy {model!r} ({', '.join(STRATEGY_NAMES)})")
        default_label = f"SfM {model}{' (checked)' if model == 'auto' else ''}"
        return Method(label or default_label + (f", {features}" if features else ""), kind, model,
                      features=features or None)
    default_label = LABELS[kind] if model == DEFAULT_MODELS.get(kind) else f"{LABELS[kind]} [{model}]"
    if kind == "colmap" and features:
        default_label = f"COLMAP ({features})"
    elif features:
        default_label += f", {features}"
    if guidance:
        default_label += ", unguided" if guidance == "off" else f", guidance {guidance}"
    return Method(label or default_label, kind, model, guidance=guidance or None, features=features or None)


@dataclass
class BenchScene:
    """A scene of the benchmark: folder, group ("synthetic" / "real"), kind (the split file's scene kind,
    else the group), and its cameras (internal)."""

    name: str
    folder: Path
    group: str
    scene: object  # rayinit.scene.Scene
    kind: str = ""


def load_scenes(conf: dict, cache: Path) -> list[BenchScene]:
    """The benchmark's scenes in order: synthetic split (written to ``cache`` if absent), then scene
    folders, then the split's validation scenes. FileNotFoundError names a missing folder."""
    from rayinit.data.scene_dataset import masks_beside
    from rayinit.data.splits import resolve_path
    from rayinit.io import read_scene

    folders: list[tuple[Path, str]] = []
    kinds: dict[str, str] = {}
    syn = conf.get("synthetic")
    if syn:
        root = cache / f"synthetic_views{syn['views']}_size{syn['size']}"
        folders += [(synthetic_scene(root, syn["seed"] + k, syn["views"], syn["size"]), "synthetic")
                    for k in range(syn["scenes"])]
    for s in conf.get("scenes") or []:
        folders.append((resolve_path(s), "real"))
    if conf.get("split"):
        from rayinit.data.splits import load_split

        split = load_split(conf["split"])
        folders += [(p, "real") for p in split.validation]
        kinds = split.kinds
    scenes = []
    for folder, group in folders:
        if not folder.exists():
            raise FileNotFoundError(f"benchmark scene not found: {folder}")
        scene = read_scene(folder)
        if len(scene) < max(conf["n_views"]):
            raise ValueError(f"{folder}: {len(scene)} views, fewer than N = {max(conf['n_views'])}")
        scene.masks = masks_beside(folder, scene)
        scenes.append(BenchScene(folder.name, folder, group, scene, kinds.get(folder.name) or group))
    if not scenes:
        raise ValueError("the benchmark has no scenes (no synthetic split, scene folder or split)")
    return scenes


def synthetic_scene(root: Path, seed: int, views: int, size: int) -> Path:
    """The held-out synthetic scene of ``seed`` under ``root``, rendered (atomically) if absent."""
    from rayinit import synth
    from rayinit.data.synthetic import synthesize
    from rayinit.io.atomic import atomic_output

    folder = root / synth.scene_name(seed)
    if not folder.is_dir():
        root.mkdir(parents=True, exist_ok=True)
        with atomic_output(folder) as tmp:
            synth.write_scene(synthesize(seed, views, size), tmp)
    return folder


def draw_views(n_total: int, n: int, seed: int, scene_index: int, draw: int) -> list[int]:
    """The view indices of draw ``draw`` of N = ``n`` from scene ``scene_index`` (seeded, no repeats)."""
    rng = np.random.default_rng([seed, scene_index, n, draw, 17])
    return sorted(rng.choice(n_total, n, replace=False).tolist())


def stage_views(scene, ids: list[int], folder: Path) -> tuple[Path, Path | None]:
    """Links to views ``ids`` of a Scene (and their masks, when every one has a mask file) under
    ``folder``: (images folder, masks folder or None), ready for ``rayinit run``."""
    images = folder / "images"
    images.mkdir(parents=True)
    for i in ids:
        os.symlink(scene.images[i].absolute(), images / scene.images[i].name)
    if scene.masks is None or any(scene.masks[i] is None or not Path(scene.masks[i]).is_file() for i in ids):
        return images, None
    masks = folder / "masks"
    masks.mkdir()
    for i in ids:
        mask = Path(scene.masks[i])
        os.symlink(mask.absolute(), masks / f"{scene.images[i].stem}{mask.suffix}")
    return images, masks


# ----------------------------------------------------------------------------------------------
# methods: each returns (R (N, 3, 3), t (N, 3), valid (N,)) world-to-camera OpenCV, in image-set order


_MODELS: dict[str, object] = {}


def _model(name: str):
    from rayinit.models import load_model

    if name not in _MODELS:
        _MODELS[name] = load_model(name)
    return _MODELS[name]


def _learned(method: Method, image_set, work: Path, run_conf: dict, seed: int) -> tuple:
    """The predictor of a learned kind with its default settings on the method's model, unguided."""
    name = RT if method.kind == "rt" else method.kind
    pred = predictors.predict(name, image_set.rgb_arrays(), image_set.boxes,
                              {"model": _model(method.model), "seed": seed})[0]
    return pred["R"], pred["t"], np.ones(len(image_set), bool), {"K": original_K(image_set, pred["K"])}


_VIEWS: dict[tuple[str, int], object] = {}


def _exact(method: Method, bench: BenchScene, ids: list[int], image_set, run_conf: dict, seed: int) -> tuple:
    """The learned prediction (the run's sampler) guided by exact matches from the rendered depth of a
    synthetic scene (re-rendered from its seed: same seed, same views)."""
    from rayinit import synth
    from rayinit.data.correspondences import exact_matches
    from rayinit.data.synthetic import synthesize
    from rayinit.stages import fallback

    if bench.group != "synthetic":
        raise ValueError(f"{bench.name}: exact matches need a synthetic scene (rendered depth)")
    size = int(bench.scene.cameras.sizes[0][0])
    key = (bench.name, size)
    if key not in _VIEWS:
        scene_seed = int(bench.name.removeprefix("scene_"))
        if synth.scene_name(scene_seed) != bench.name:
            raise ValueError(f"{bench.name}: not a synthetic scene name")
        _VIEWS.clear()  # one scene at a time: the draws of a scene follow each other
        _VIEWS[key] = synthesize(scene_seed, len(bench.scene), size)
    matches = exact_matches(_VIEWS[key], seed, ids=ids)
    conf = {**run_conf["fallback"], "method": "diffusion", "model": _model(method.model), "seed": seed,
            "guidance": method.guidance or "final"}
    pred = fallback.predict(image_set, conf, matches)[0]
    return pred["R"], pred["t"], np.ones(len(image_set), bool), {
        "pairs": len(matches), "matches": int(sum(len(p) for p, _ in matches.values())),
        "energy": pred.get("energy")}


def _database(image_set, work: Path, conf: dict, shared: dict) -> tuple[Path, float]:
    """A copy of the draw's SfM database for ``conf`` (features extracted and, for learned features,
    matched once per features setting, then verified (and, for rayinit's checked strategies, screened)
    once per verification setting; ``shared`` holds them) and the seconds it took to make."""
    from rayinit import verification
    from rayinit.stages.sfm import features as stage

    extracted = stage.extraction_key(conf)
    # rayinit's checked strategies read screened pairs (verification.screen_pairs); COLMAP alone all it
    # verified
    matched = extracted + json.dumps([conf["two_view"], conf["verify"]], sort_keys=True)
    if matched not in shared:
        if extracted not in shared:
            path = work / f"features{len(shared)}.db"
            t0 = time.perf_counter()
            stage.extract(conf, image_set, path)
            shared[extracted] = (path, time.perf_counter() - t0)
        path = work / f"matches{len(shared)}.db"
        shutil.copyfile(shared[extracted][0], path)
        t0 = time.perf_counter()
        stage.verified(conf, path)
        if conf["verify"]:
            verification.screen_pairs(path, image_set, stage.screening_rule(conf["features"]), quiet=True)
        shared[matched] = (path, shared[extracted][1] + time.perf_counter() - t0)
    path, seconds = shared[matched]
    copy_path = work / f"db{len(list(work.glob('db*')))}"
    copy_path.mkdir()
    shutil.copyfile(path, copy_path / "database.db")
    return copy_path / "database.db", seconds


def sfm_conf(method: Method, run_conf: dict, seed: int, threads: int | None) -> dict:
    """The SfM conf of an SfM-kind method: COLMAP alone = incremental mapping with COLMAP's two-view
    and mapper defaults and no checks; ``sfm@NAME`` = the run conf with strategy NAME (checked only
    for ``auto``)."""
    from rayinit.stages import sfm

    conf = {**run_conf["sfm"], "seed": seed, "features": method.features or "sift"}
    if threads:
        conf["num_threads"] = threads
    if method.kind == "colmap":
        return sfm.colmap_alone(conf)
    return {**conf, "strategy": method.model, "verify": method.model == "auto"}


def _sfm(method: Method, image_set, work: Path, conf: dict, shared: dict) -> tuple:
    from rayinit.stages import sfm

    database, db_seconds = _database(image_set, work, conf, shared)
    t0 = time.perf_counter()
    map_ = sfm.map_and_cascade if conf["verify"] else sfm.map_database  # COLMAP alone: no cascade
    result = map_(conf, image_set, database, database.parent)
    sol = result.solution
    extra = {"registered": int(sol.posed.sum()), "models": result.n_models, "strategy": result.strategy,
             "K": original_K(image_set, sol.K), "seconds": round(db_seconds + time.perf_counter() - t0, 3)}
    return sol.R, sol.t, sol.posed, extra


def read_posed(out_dir: Path, names: list[str]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """World-to-camera OpenCV (R, t) and K (pixels of the input images) of the images ``names`` from
    ``out_dir/transforms.json`` (as a ``rayinit run`` wrote it), and ``valid``: False (identity pose and
    K) where the file has no frame."""
    from rayinit.io import read_transforms

    result = read_transforms(out_dir / "transforms.json")
    n = len(names)
    R, t, valid = np.tile(np.eye(3), (n, 1, 1)), np.zeros((n, 3)), np.zeros(n, bool)
    K = np.tile(np.eye(3), (n, 1, 1))
    for k, name in enumerate(result.names):
        j = names.index(Path(name).name)
        R[j], t[j], K[j], valid[j] = result.cameras.R[k], result.cameras.t[k], result.cameras.K[k], True
    return R, t, K, valid


def original_K(image_set, K: np.ndarray) -> np.ndarray:
    """K (N, 3, 3) in processing pixels of ``image_set`` -> pixels of its original images."""
    scale = np.array([np.diag([*im.scale, 1.0]) for im in image_set])
    return scale @ K


def no_information_K(image_set) -> np.ndarray:
    """The no-information intrinsics (pixels of the original images): COLMAP's default focal prior, 1.2 x
    the longer side, principal point at the image centre."""
    from rayinit.image_set import DEFAULT_FOCAL

    K = np.tile(np.eye(3), (len(image_set), 1, 1))
    for k, im in enumerate(image_set):
        W, H = im.size
        K[k, 0, 0] = K[k, 1, 1] = DEFAULT_FOCAL * max(W, H)
        K[k, :2, 2] = W / 2, H / 2
    return K


def focal_errors(K: np.ndarray | None, gt_K: np.ndarray, valid: np.ndarray) -> list[float | None]:
    """|f / f_true - 1| per image, f the mean of fx and fy (both in pixels of the same image); None where
    the image has no pose or the method gives no K."""
    if K is None:
        return [None] * len(gt_K)
    f = (K[:, 0, 0] + K[:, 1, 1]) / 2
    f_true = (gt_K[:, 0, 0] + gt_K[:, 1, 1]) / 2
    return [round(float(abs(a / b - 1)), 5) if ok else None
            for a, b, ok in zip(f, f_true, valid, strict=True)]


def focal_scores(errors: list[float | None]) -> dict:
    """A draw's focal metrics: share of the posed images within 5 % / 10 % of the true focal, median error
    (None where no image has a K), and the counts the report pools."""
    e = np.array([x for x in errors if x is not None])
    if not len(e):
        return {"focal@5": None, "focal@10": None, "focal_med": None, "n_focal": 0, "n_focal5": 0,
                "n_focal10": 0}
    return {"focal@5": float(np.mean(e < 0.05)), "focal@10": float(np.mean(e < 0.10)),
            "focal_med": float(np.median(e)), "n_focal": len(e), "n_focal5": int(np.sum(e < 0.05)),
            "n_focal10": int(np.sum(e < 0.10))}


def _pipeline(method: Method, images_dir: Path, masks_dir: Path | None, work: Path, run_conf: dict,
              seed: int, threads: int | None) -> tuple:
    """The whole pipeline in the method's mode (auto / rays), every pose written; in the extra ``levels``,
    each image's confidence level (None unposed), and ``supported``: those ``--unsupported drop`` writes
    (SfM, refined or guided)."""
    from rayinit import run
    from rayinit.stages import export
    from rayinit.stages.export import confidence

    conf = {**copy.deepcopy(run_conf), "export": export.confs["minimal"]}
    if threads:
        conf["sfm"]["num_threads"] = conf["matches"]["num_threads"] = threads
    out = work / f"run_{method.kind}_{len(list(work.glob('run_*')))}"
    # every pose scored; "supported" says which have support
    report = run.main(images_dir, out, mode=method.kind, masks=masks_dir, model=method.model, seed=seed,
                      unsupported="keep", guidance=method.guidance or "final", features=method.features,
                      conf=conf)
    names = sorted(p.name for p in images_dir.iterdir())
    R, t, K, valid = read_posed(out, names)
    source = {r["name"]: r["source"] for r in report["images"]}
    level = {r["name"]: (r.get("confidence") or {}).get("level") for r in report["images"]}
    sources = list(source.values())
    return R, t, valid, {"K": K, "sources": {s: sources.count(s) for s in sorted(set(sources))},
                         "strategy": report.get("sfm", {}).get("strategy"),
                         "features": report["options"]["features"],
                         "levels": [level.get(name) for name in names],
                         "supported": confidence.supported([level.get(name) for name in names]).tolist()}


def registered_scores(R: np.ndarray, t: np.ndarray, gt_R: np.ndarray, gt_t: np.ndarray, posed: np.ndarray,
                      registered: np.ndarray) -> dict:
    """Scores of a method's own poses (world-to-camera OpenCV): ``n_wrong``, how many posed images are
    > 15 deg off (per-image median relative-rotation error to the other posed images), and
    ``n_wrong_supported`` how many of the ``registered`` ones; ``cc@0.1 reg``, the share of the
    ``registered`` images (SfM-posed or refined on matches; = posed for SfM methods) within 0.1 of the
    scene scale after a similarity fitted on them alone (None with fewer than 3)."""
    from rayinit.metrics import camera_center_errors, per_image_rotation_errors

    errors = per_image_rotation_errors(R, gt_R, valid=posed)
    wrong = errors > 15.0 if posed.sum() >= 2 else np.zeros(len(posed), bool)
    cc = None
    if registered.sum() >= 3:
        cc = float(np.mean(camera_center_errors(R, t, gt_R, gt_t, valid=registered)[registered] < 0.1))
    return {"n_wrong": int(np.sum(wrong & posed)), "cc@0.1 reg": cc,
            "n_wrong_supported": int(np.sum(wrong & posed & registered))}


# the rules of which images ``--unsupported drop`` writes, by level: today's, and the one before images in
# unanchored BA groups got their own level (they were "refined", so written)
WRITE_RULES = {"unanchored_dropped": ("unanchored", "unsupported"), "unanchored_kept": ("unsupported",)}


def written_precision(levels: list[str | None], rot_errors: np.ndarray, threshold: float = 15.0) -> dict:
    """Per rule of ``WRITE_RULES``: the images ``--unsupported drop`` writes (every posed one where the rule
    leaves none), the pairs of them and how many of those pairs have a relative-rotation error under
    ``threshold`` deg (``rot_errors`` over ``metrics.pair_indices`` of the draw): the precision of what
    is written, on the same poses."""
    from rayinit.metrics import pair_indices

    posed = np.array([v is not None for v in levels])
    pi, pj = pair_indices(len(levels))
    out = {}
    for rule, dropped in WRITE_RULES.items():
        keep = posed & np.array([v not in dropped for v in levels])
        keep = keep if keep.any() else posed
        both = keep[pi] & keep[pj]
        out[rule] = {"images": int(keep.sum()), "pairs": int(both.sum()),
                     "right": int(np.sum(np.asarray(rot_errors)[both] < threshold))}
    return out


# ----------------------------------------------------------------------------------------------
# one draw


def run_draw(job: dict) -> list[dict]:
    """Every method on one draw: job = {scene (BenchScene), scene_index, n, draw, ids, methods, conf}.
    Returns one record per method (metrics, errors, seconds, all_posed, extra)."""
    from rayinit import run
    from rayinit.metrics import evaluate_cameras
    from rayinit.stages import images

    bench, ids, conf = job["scene"], job["ids"], job["conf"]
    run_conf = run.merged_conf(conf["run_conf"])
    gt = bench.scene.cameras.subset(ids)
    order = np.argsort([bench.scene.images[i].name for i in ids], kind="stable")
    gt_R, gt_t, gt_K = gt.R[order], gt.t[order], gt.K[order]
    key = [conf["seed"], job["scene_index"], job["n"], job["draw"], 23]
    seed = int(np.random.default_rng(key).integers(2**31))
    records, shared = [], {}
    with tempfile.TemporaryDirectory(prefix="rayinit-bench-") as tmp:
        work = Path(tmp)
        images_dir, masks_dir = stage_views(bench.scene, ids, work / "input")
        image_set = images.main(run_conf["images"], images_dir, work / "work", masks=masks_dir)
        if len(image_set) != len(ids):
            raise ValueError(f"{bench.name}: {len(ids) - len(image_set)} drawn image(s) unreadable")
        for method in job["methods"]:
            t0 = time.perf_counter()
            extra, error = {}, None
            try:
                if method.func is not None:
                    R, t, valid = method.func(image_set, work)
                elif method.kind in PIPELINE_KINDS:
                    R, t, valid, extra = _pipeline(method, images_dir, masks_dir, work, run_conf, seed,
                                                   conf.get("sfm_threads"))
                elif method.kind == "exact":
                    R, t, valid, extra = _exact(method, bench, ids, image_set, run_conf, seed)
                elif method.kind == "constant":
                    n = len(ids)
                    R, t, valid = np.tile(np.eye(3), (n, 1, 1)), np.zeros((n, 3)), np.ones(n, bool)
                    extra = {"K": no_information_K(image_set)}
                elif method.kind in ("colmap", "sfm"):
                    method_conf = sfm_conf(method, run_conf, seed, conf.get("sfm_threads"))
                    R, t, valid, extra = _sfm(method, image_set, work, method_conf, shared)
                else:
                    R, t, valid, extra = _learned(method, image_set, work, run_conf, seed)
            except (RuntimeError, ValueError, np.linalg.LinAlgError, run.RunError) as err:
                n, error = len(ids), str(err)
                R, t, valid = np.tile(np.eye(3), (n, 1, 1)), np.zeros((n, 3)), np.zeros(n, bool)
            seconds = extra.pop("seconds", time.perf_counter() - t0)
            valid = np.asarray(valid, bool)
            m = evaluate_cameras(R, t, gt_R, gt_t, valid=valid)
            supported = np.asarray(extra.pop("supported", valid), bool)
            focal = focal_errors(extra.pop("K", None), gt_K, valid)
            reg = registered_scores(R, t, gt_R, gt_t, valid, supported)
            levels = extra.get("levels")
            if levels is not None:
                reg["written"] = written_precision(levels, m["rot_errors"])
            records.append({
                "scene": bench.name, "group": bench.group, "kind_of_scene": bench.kind,
                "scene_index": job["scene_index"], "n": job["n"],
                "draw": job["draw"], "views": [int(i) for i in ids], "method": method.label,
                "kind": method.kind, "model": method.model, "seconds": round(seconds, 3),
                "all_posed": bool(np.all(valid)), "n_posed": int(np.sum(valid)),
                "n_supported": int(supported.sum()), **reg,
                **{k: m[k] for k in ("rot@5", "rot@15", "rot@30", "cc@0.05", "cc@0.1", "cc@0.2", "rot_auc",
                                     "cc_auc")},
                "rot_errors": [round(float(e), 3) for e in m["rot_errors"]],
                "cc_errors": [None if not np.isfinite(e) else round(float(e), 5) for e in m["cc_errors"]],
                "focal_errors": focal, **focal_scores(focal),
                "extra": extra, "error": error})
    return records


def _init_worker(threads: int) -> None:
    import torch

    torch.set_num_threads(threads)
    from rayinit.run import setup_logging

    setup_logging(quiet=True)


# ----------------------------------------------------------------------------------------------
# main


def machine() -> dict:
    import torch

    cpu = platform.processor() or platform.machine()
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    return {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(),
            "torch": torch.__version__, "torch_threads": torch.get_num_threads(),
            "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None}


def resolve_conf(conf: str | dict, **changes) -> dict:
    """A named conf (``confs``) or a dict, with ``changes`` (None values ignored) -> complete conf."""
    base = copy.deepcopy(confs[conf] if isinstance(conf, str) else {**confs["full"], **conf})
    for key, value in changes.items():
        if value is not None:
            if key not in base:
                raise ValueError(f"unknown benchmark setting {key!r}")
            base[key] = value
    if base["draws"] < 1 or min(base["n_views"]) < 2:
        raise ValueError(f"need draws >= 1 and every N >= 2, got draws {base['draws']}, N {base['n_views']}")
    base["methods"] = [parse_method(m) for m in base["methods"]]
    return base


def main(conf: str | dict, output: str | os.PathLike, cache: str | os.PathLike | None = None,
         workers: int = 1, resume: bool = False, overwrite: bool = False, progress: bool = True,
         name: str | None = None, baseline: str | None = None, **changes) -> dict:
    """Run the benchmark into ``output`` (see the module docstring); returns ``benchmark_report.write``'s
    dict. ``conf``: a name in ``confs`` or a dict over "full"; ``changes`` override its entries.
    ``baseline``: the label of the method paired differences are taken against (default: COLMAP alone
    when it is among the methods, else the no-information answer)."""
    from tqdm import tqdm

    from rayinit import benchmark_report as report
    from rayinit.io import check_writable

    name = name or (conf if isinstance(conf, str) else "custom")
    conf = resolve_conf(conf, **changes)
    output = Path(output)
    log_path = output / "draws.jsonl"
    if not resume:
        check_writable(output, overwrite)
        if output.exists() and overwrite:
            log_path.unlink(missing_ok=True)
    output.mkdir(parents=True, exist_ok=True)
    scenes = load_scenes(conf, Path(cache) if cache else REPO / "runs" / "benchmark_cache")
    done: set[tuple] = set()
    records: list[dict] = []
    if resume and log_path.is_file():
        for line in log_path.read_text().splitlines():
            if line.strip():
                rec = json.loads(line)
                records.append(rec)
                done.add((rec["scene"], rec["n"], rec["draw"], rec["method"]))
    labels = [m.label for m in conf["methods"]]
    if len(set(labels)) != len(labels):
        raise ValueError(f"two methods share a label: {labels}")
    jobs = []
    for k, bench in enumerate(scenes):
        for n in conf["n_views"]:
            for d in range(conf["draws"]):
                todo = [m for m in conf["methods"] if (bench.name, n, d, m.label) not in done]
                if todo:
                    ids = draw_views(len(bench.scene), n, conf["seed"], k, d)
                    jobs.append({"scene": bench, "scene_index": k, "n": n, "draw": d, "ids": ids,
                                 "methods": todo, "conf": conf})
    t0 = time.perf_counter()
    bar = tqdm(total=len(jobs), desc=f"benchmark {name}", unit="draw", file=sys.stderr, disable=not progress)
    with open(log_path, "a") as log:
        def keep(new: list[dict]) -> None:
            for rec in new:
                log.write(json.dumps(rec) + "\n")
            log.flush()
            records.extend(new)
            bar.update(1)

        if workers <= 1:
            from rayinit.run import setup_logging

            setup_logging(quiet=True)
            for job in jobs:
                keep(run_draw(job))
        else:
            import multiprocessing as mp

            with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=_init_worker,
                                     initargs=(1,)) as pool:
                for new in pool.map(run_draw, jobs):
                    keep(new)
    bar.close()
    methods = [{**m.__dict__, "func": None} for m in conf["methods"]]
    command = " ".join(["rayinit", "benchmark", *sys.argv[2:]]) if sys.argv[1:2] == ["benchmark"] else None
    meta = {"conf_name": name, "conf": {**conf, "methods": methods}, "machine": machine(), "workers": workers,
            "wall_s": round(time.perf_counter() - t0, 1), "command": command,
            "scenes": [{"name": s.name, "group": s.group, "folder": str(s.folder), "views": len(s.scene)}
                       for s in scenes]}
    wanted = {(s.name, n, d, m) for s in scenes for n in conf["n_views"] for d in range(conf["draws"])
              for m in labels}
    records = [r for r in records if (r["scene"], r["n"], r["draw"], r["method"]) in wanted]
    if baseline is None:  # COLMAP alone where it ran, else the no-information answer
        baseline = next((LABELS[k] for k in ("colmap", "constant") if LABELS[k] in labels), None)
    if baseline is not None and baseline not in labels:
        raise ValueError(f"baseline {baseline!r} is not a method of this run ({', '.join(labels)})")
    return report.write(output, records, meta, labels, conf["n_views"], baseline)


def predictor_help() -> str:
    """The learned predictors of the registry as the module docstring's last paragraph (--help)."""
    lines = [f"  {name:<11} {LABELS[name]} (default model {DEFAULT_MODELS[name]!r})"
             for name in predictors.NAMES]
    return "\nLearned predictors (``rayinit.predictors``), each a KIND:\n" + "\n".join(lines) + "\n"


def register(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the ``benchmark`` sub-command."""
    parser = subparsers.add_parser(
        "benchmark", help="the paper's protocol for every method on synthetic and real scenes",
        description=__doc__ + predictor_help(), formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("-o", "--output", default=None, metavar="DIR",
                        help="results folder (default runs/benchmark_<conf>)")
    parser.add_argument("--conf", choices=sorted(confs), default="full",
                        help="named settings: full (default: N = 2..8, 5 draws, synthetic split + fox + "
                        "ethiopian_head), quick (10 synthetic scenes, N = 3 and 8, 2 draws), real_val "
                        "(validation scenes of configs/splits/train_real.json, N = 3, 5, 8), sfm_real_val "
                        "(the SfM strategies, checked auto and the pipeline against COLMAP alone on those "
                        "scenes, one SfM thread), sfm_other (the same on fox, ethiopian_head and 512-px "
                        "synthetic scenes), prior (a learned model against the no-information answer on "
                        "the synthetic and the real validation split; add models with --method), "
                        "guided_real_val (rays and auto with and without match guidance, COLMAP alone and "
                        "the no-information answer on the real validation split, 3 draws), guided_other "
                        "(the same on fox, ethiopian_head and 512-px synthetic scenes), guided_exact "
                        "(the guided sampler on exact correspondences of the synthetic split), "
                        "features_real_val "
                        "(COLMAP alone and the pipeline with SIFT and each fast learned matcher on the real "
                        "validation split, 3 draws), features_other (the same on fox, ethiopian_head and "
                        "512-px synthetic scenes, 2 draws)")
    parser.add_argument("--quick", action="store_true", help="same as --conf quick")
    parser.add_argument("--scenes", nargs="*", default=None, metavar="DIR",
                        help="scene folders with known cameras (replace the conf's real scenes)")
    parser.add_argument("--split", default=None, help="also the validation scenes of this split file")
    parser.add_argument("--no-synthetic", action="store_true", help="leave out the synthetic split")
    parser.add_argument("--synthetic-scenes", type=int, default=None, metavar="K",
                        help="number of held-out synthetic scenes")
    parser.add_argument("--n-views", type=int, nargs="+", default=None, metavar="N", help="values of N")
    parser.add_argument("--draws", type=int, default=None, help="draws per scene and N")
    parser.add_argument("--seed", type=int, default=None, help="draw seed (default 0)")
    parser.add_argument("--method", action="append", default=None,
                        metavar="[LABEL=]KIND[+GUIDANCE][:FEATURES][@MODEL]",
                        help=f"a method (repeat; default: the conf's): KIND in {', '.join(KINDS)}")
    parser.add_argument("--fast-run", action="store_true", help="rayinit run's --fast settings for SfM and "
                        "the auto pipeline (smaller processing copies)")
    parser.add_argument("--workers", type=int, default=1, help="draws in parallel (processes; default 1)")
    parser.add_argument("--threads", type=int, default=None, help="torch and SfM threads (single worker); "
                        "1 makes COLMAP deterministic: reruns give the same numbers")
    parser.add_argument("--baseline", default=None, metavar="LABEL", help="method label for the paired "
                        "differences (default: COLMAP alone, when it runs)")
    parser.add_argument("--cache", default=None, help="where the synthetic split is rendered "
                        "(default runs/benchmark_cache)")
    parser.add_argument("--resume", action="store_true", help="continue OUTPUT/draws.jsonl")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing OUTPUT")
    parser.set_defaults(func=run)
    return parser


def run(args: argparse.Namespace) -> int:
    import torch

    if args.threads:
        torch.set_num_threads(args.threads)
    name = "quick" if args.quick else args.conf
    base = confs[name]
    syn = None if args.no_synthetic else copy.deepcopy(base["synthetic"])
    if args.synthetic_scenes is not None:
        syn = {**(syn or confs["full"]["synthetic"]), "scenes": args.synthetic_scenes}
    changes = {"scenes": args.scenes, "split": args.split, "n_views": args.n_views, "draws": args.draws,
               "seed": args.seed, "methods": args.method, "run_conf": "fast" if args.fast_run else None,
               "sfm_threads": args.threads}
    conf = {**copy.deepcopy(base), "synthetic": syn} if (args.no_synthetic or args.synthetic_scenes) else name
    out = Path(args.output or REPO / "runs" / f"benchmark_{name}")
    res = main(conf, out, args.cache, args.workers, args.resume, args.overwrite, name=name,
               baseline=args.baseline, **changes)
    print(res["markdown"])
    print(f"results in {out} ({res['meta']['wall_s']:.0f} s)")
    return 0
