"""Per-image evidence of every SfM strategy on sparse draws of the *training* scenes, with each posed
image's true rotation error: the data the thresholds of ``rayinit.stages.sfm.checks`` were set from (the
validation scenes are kept for ``rayinit benchmark``).

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/sfm_checks_tuning.py --out runs/sfm_tuning.jsonl
    .venv/bin/python benchmarks/sfm_checks_tuning.py --out runs/sfm_tuning.jsonl --summary

One JSON line per (scene, N, draw, strategy, image): the image's ``image_stats`` and ``error_deg``, the
median over the other images the strategy posed of the relative-rotation error against the known
cameras. ``--summary`` replays the rule of ``rayinit.stages.sfm.checks.decide`` on that evidence for the
default thresholds and variants of each, and prints rot@15 over all pairs, the share of draws with
every image posed, how many posed images are wrong (> 15 deg) and the share of posed images whose focal
is within 10 % of the truth (f@10; evidence collected since the intrinsics check records
``focal_error``).
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np

from rayinit import benchmark
from rayinit.data.splits import load_split
from rayinit.database import guidance_matches
from rayinit.io import read_scene
from rayinit.metrics import per_image_rotation_errors, rotation_angle_deg
from rayinit.stages import images, sfm
from rayinit.stages.sfm import checks as sfm_checks
from rayinit.stages.sfm import features

# the checks before the two-view evidence (commit acc1fb4): the "before" row of every summary
PREVIOUS = {"min_observations": 30, "small_model": 3, "min_small_model_observations": 60, "two_view_pairs": 0,
            "two_view_veto_deg": 0.0}


def image_errors(rot: dict[int, np.ndarray], gt_R: np.ndarray) -> dict[int, float]:
    """Median relative-rotation error (deg) of each posed image to the other posed images."""
    ids = sorted(rot)
    errors = per_image_rotation_errors(np.array([rot[i] for i in ids]), gt_R[ids])
    return dict(zip(ids, errors.tolist(), strict=True))


def focal_errors(rec, image_set, gt_f: np.ndarray) -> dict[int, float]:
    """|f / f_true - 1| of each registered image's camera (f the mean of fx, fy; the views are processed
    at their own size, so work pixels are the pixels of the known cameras)."""
    names = {name: i for i, name in enumerate(image_set.work_names)}
    out = {}
    for im in rec.images.values():
        if im.has_pose and im.name in names:
            K = rec.cameras[im.camera_id].calibration_matrix()
            i = names[im.name]
            out[i] = round(float(abs((K[0, 0] + K[1, 1]) / 2 * image_set[i].scale.mean() / gt_f[i] - 1)), 5)
    return out


def collect(out: Path, n_views: list[int], draws: int, seed: int, features_name: str) -> None:
    done = set()
    if out.is_file():
        done = {(r["scene"], r["n"], r["draw"]) for r in map(json.loads, out.read_text().splitlines())}
    scenes = load_split("train_real").train
    with open(out, "a") as log:  # scenes in a fixed shuffled order: a partial run covers every kind
        for k in np.random.default_rng(0).permutation(len(scenes)).tolist():
            folder = scenes[k]
            scene = read_scene(folder)
            for n in n_views:
                for d in range(draws):
                    if (folder.name, n, d) in done or len(scene) < n:
                        continue
                    ids = benchmark.draw_views(len(scene), n, seed, k, d)
                    with tempfile.TemporaryDirectory(prefix="rayinit-tune-") as tmp:
                        work = Path(tmp)
                        images_dir, _ = benchmark.stage_views(scene, ids, work / "input")
                        image_set = images.main(images.confs["default"], images_dir, work / "work")
                        order = np.argsort([scene.images[i].name for i in ids], kind="stable")
                        gt = scene.cameras.subset(ids)
                        gt_R, gt_f = gt.R[order], ((gt.K[:, 0, 0] + gt.K[:, 1, 1]) / 2)[order]
                        conf = {**sfm.confs["default"], "num_threads": 1, "features": features_name}
                        result = sfm.main({**conf, "mapping": False}, image_set, work / "sfm")
                        pairs = [p for p in guidance_matches(result.database, image_set) if p.verified]
                        rows = []
                        for name in sfm.strategies:
                            rec, _ = sfm.reconstruct(conf, image_set, result.database, work / name, name)
                            if rec is None:
                                rows.append({"strategy": name, "image": None})
                                continue
                            stats = sfm_checks.image_stats(rec, image_set, pairs)
                            rot = sfm_checks.rotations(rec, image_set)
                            errors = image_errors(rot, gt_R)
                            focal = focal_errors(rec, image_set, gt_f)
                            rows += [{"strategy": name, "image": i, "error_deg": errors[i], **s,
                                      "focal_error": focal[i], "R": rot[i].round(6).tolist(),
                                      "R_true": gt_R[i].round(6).tolist()}
                                     for i, s in stats.items()]
                    for row in rows:
                        log.write(json.dumps({"scene": folder.name, "n": n, "draw": d, **row}) + "\n")
                    log.flush()
                    posed = {s: sum(r["image"] is not None for r in rows if r["strategy"] == s)
                             for s in sfm.strategies}
                    print(folder.name, n, d, posed, flush=True)


def _simulate(conf: dict, draw: list[dict], n: int, order: tuple) -> tuple[str | None, list[int]]:
    """The strategy and images ``--sfm auto`` would keep on one draw's evidence (strategies tried in
    ``order``, stopping once every image passes)."""
    evidence = []
    for name in order:
        rows = [r for r in draw if r["strategy"] == name and r["image"] is not None]
        evidence.append((name, {r["image"]: r for r in rows}, {r["image"]: np.array(r["R"]) for r in rows}))
        chosen, checks, _ = sfm_checks.decide(conf, evidence)
        kept = [i for i, c in checks.get(chosen, {}).items() if all(c.values())]
        if len(kept) == n:
            break
    return chosen, kept


def _focal_score(draw: list[dict], strategy: str | None, kept: list[int]) -> tuple[int, int]:
    """(kept images whose focal is within 10 % of the truth, kept images with a recorded focal error)."""
    e = [r["focal_error"] for r in draw if r["strategy"] == strategy and r["image"] in kept
         and r.get("focal_error") is not None]
    return sum(x < 0.10 for x in e), len(e)


def _score(draw: list[dict], strategy: str | None, kept: list[int]) -> tuple[int, int, int]:
    """(pairs within 15 deg, posed images, posed images > 15 deg off) of the images ``kept`` of one
    strategy's model."""
    rows = {r["image"]: r for r in draw if r["strategy"] == strategy and r["image"] in kept}
    R = {i: np.array(r["R"]) for i, r in rows.items()}
    G = {i: np.array(r["R_true"]) for i, r in rows.items()}
    err = {(i, j): float(rotation_angle_deg((R[i] @ R[j].T) @ (G[i] @ G[j].T).T))
           for i in R for j in R if i < j}
    good = sum(e <= 15 for e in err.values())
    if len(R) < 2:
        return good, len(R), 0
    wrong = sum(np.median([e for (a, b), e in err.items() if i in (a, b)]) > 15 for i in R)
    return good, len(R), int(wrong)


def scene_kinds(index: Path) -> dict[str, str]:
    """Scene -> coarse kind (object 360, partial arc, forward-facing, scene, synthetic) from INDEX.md."""
    kinds = {}
    for line in index.read_text().splitlines():
        cells = [c.strip() for c in line.split("|")]
        if len(cells) > 3 and cells[1] not in ("scene", "---"):
            kind = cells[2]
            kinds[cells[1]] = next((k for k in ("object 360", "forward-facing", "synthetic", "scene")
                                    if k in kind), "partial arc")
    return kinds


def summary(out: Path, features_name: str) -> None:
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    draws: dict = {}
    for r in rows:
        draws.setdefault((r["scene"], r["n"], r["draw"]), []).append(r)
    print(f"{len(draws)} draws of {len({k[0] for k in draws})} training scenes")
    base = sfm_checks.for_features(features.spec(features_name).get("checks", "default"))
    variants = {"incremental, unchecked": None, f"default for {features_name}": {},
                "SIFT-tuned rule before the two-view evidence": {**sfm_checks.confs["default"], **PREVIOUS}}
    variants |= {f"min_observations={v}": {"min_observations": v} for v in (15, 60, 100, 150)}
    variants |= {f"max_disagreement_deg={v}": {"max_disagreement_deg": v} for v in (2.0, 10.0, 1e9)}
    variants |= {f"small_model={k}, min {v}": {"small_model": k, "min_small_model_observations": v}
                 for k, v in ((0, 0), (2, 60), (3, 30), (3, 100), (4, 60))}
    variants |= {"small rule for every strategy": {"small_model_strategies": tuple(sfm.strategies)}}
    variants |= {"min_obs 15, no small rule": {"min_observations": 15, "small_model": 0},
                 "min_obs 20, no small rule": {"min_observations": 20, "small_model": 0},
                 "min_obs 15, small 3 min 30": {"min_observations": 15, "small_model": 3,
                                                "min_small_model_observations": 30}}
    variants |= {f"disagreement={v}": {"disagreement": v} for v in ("both", "later", "vote")}
    variants |= {f"vote, max_disagreement_deg={v}": {"disagreement": "vote", "max_disagreement_deg": v}
                 for v in (10.0,)}
    variants |= {f"min_wide_points={v}": {"min_wide_points": v} for v in (0, 30)}
    variants |= {f"max_nearest_angle_deg={v}": {"max_nearest_angle_deg": v} for v in (30.0, 45.0, 90.0, 1e9)}
    variants |= {f"min_shared_points={v}": {"min_shared_points": v} for v in sfm_checks.LINKS}
    variants |= {f"no ties rule, nearest {a}": {"ties_to_first": False, "max_nearest_angle_deg": a}
                 for a in (60.0, 90.0)}
    variants |= {f"two-view {k} pairs <= {d} deg, >= {f} points": {"two_view_pairs": k, "two_view_deg": d,
                                                                    "two_view_min_observations": f}
                 for k, d, f in ((1, 5.0, 10), (2, 5.0, 10), (1, 10.0, 10), (2, 10.0, 5), (1, 5.0, 0))}
    variants |= {f"two-view {k} pairs, >= {m} inliers": {"two_view_pairs": k, "two_view_min_inliers": m}
                 for k, m in ((1, 15), (2, 15), (1, 60))}
    variants |= {f"two-view veto, {d} deg": {"two_view_veto_deg": d} for d in (10.0, 20.0, 30.0)}
    variants |= {f"two-view veto {v}, 1 pair <= {d}": {"two_view_veto_deg": v, "two_view_pairs": 1,
                                                       "two_view_deg": d}
                 for v, d in ((20.0, 5.0), (20.0, 10.0), (30.0, 5.0))}
    variants |= {f"veto 20, min_obs {m}{', 1 pair' if k else ''}":
                 {"two_view_veto_deg": 20.0, "min_observations": m, "two_view_pairs": k}
                 for m, k in ((15, 0), (15, 1), (20, 1), (60, 1), (100, 1))}
    variants |= {f"min_observations={m}, nearest {a}": {"min_observations": m, "max_nearest_angle_deg": a}
                 for m in (60, 100, 150, 200, 300) for a in (45.0, 60.0)}
    variants |= {f"min_observations={v}": {"min_observations": v} for v in (200, 300)}
    variants |= {f"veto 20, min_obs {m}, 1 pair, no small rule":
                 {"two_view_veto_deg": 20.0, "min_observations": m, "two_view_pairs": 1, "small_model": 0}
                 for m in (15, 20, 30)}
    variants |= {f"veto 20, min_obs {m}, 1 pair, nearest {a}":
                 {"two_view_veto_deg": 20.0, "min_observations": m, "two_view_pairs": 1,
                  "max_nearest_angle_deg": a}
                 for m in (30, 100, 150) for a in (45.0, 60.0)}
    variants |= {f"wide points: {w} over {a} deg": {"min_tri_angle_deg": a, "min_wide_points": w}
                 for a, w in ((4, 10), (4, 30), (8, 10), (8, 30))}
    variants |= {f"min_obs {m}, {w} points over {a} deg": {"min_observations": m, "min_tri_angle_deg": a,
                                                            "min_wide_points": w}
                 for m, a, w in ((60, 4, 30), (100, 4, 30), (100, 8, 30), (60, 8, 30))}
    variants |= {f"linked by 50, min_obs {m}": {"min_shared_points": 50, "min_observations": m}
                 for m in (20, 30, 60, 100)}
    variants |= {"linked by 50, no veto": {"min_shared_points": 50, "two_view_veto_deg": 0.0},
                 "linked by 50, no two-view rule": {"min_shared_points": 50, "two_view_pairs": 0},
                 "linked by 50, small rule": {"min_shared_points": 50, "small_model": 3}}
    variants |= {"no veto": {"two_view_veto_deg": 0.0}}
    variants |= {f"veto only under {m} points": {"two_view_veto_max_observations": m}
                 for m in (30, 60, 100, 150, 300)}
    variants |= {"veto 20, 1 pair, no small rule": {"two_view_veto_deg": 20.0, "two_view_pairs": 1,
                                                    "small_model": 0}}
    variants |= {"no intrinsics check": {"focal_ratio_default": (0.0, 1e9), "focal_ratio_exif": (0.0, 1e9),
                                         "max_principal_offset": 1e9, "max_distortion": 1e9}}
    variants |= {f"focal ratio {lo}-{hi}": {"focal_ratio_default": (lo, hi)}
                 for lo, hi in ((0.2, 4.0), (0.3, 2.6), (0.4, 2.0), (0.5, 1.5))}
    variants |= {f"max_distortion={v}": {"max_distortion": v} for v in (0.1, 0.2, 0.5, 1.0, 1e9)}
    variants |= {"incremental only": {"order": ("incremental",)},
                 "incremental + fewview": {"order": ("incremental", "incremental_fewview")},
                 "global first": {"order": ("global", "global_fewview", "incremental",
                                            "incremental_fewview")}}
    kinds = scene_kinds(load_split("train_real").root / "INDEX.md")
    names = sorted(set(kinds.values()))
    print(f"{'variant':<34} {'rot@15':>7} {'all posed':>9} {'posed':>6} {'wrong':>6} {'wrong %':>7} "
          f"{'score':>6} {'f@10':>6}  "
          + "  ".join(f"{k[:12]:>12}" for k in names) + "   (rot@15 by kind)")
    for label, change in variants.items():
        good = pairs = all_posed = posed = wrong = focal_ok = focal_n = 0
        by_kind = {k: [0, 0] for k in names}
        change = {"unchecked": True} if change is None else dict(change)
        order = change.pop("order", sfm.AUTO_ORDER)
        for (scene, n, _), draw in draws.items():
            if change.get("unchecked"):
                chosen = "incremental"
                kept = [r["image"] for r in draw if r["strategy"] == chosen and r["image"] is not None]
            else:
                chosen, kept = _simulate({**base, **change}, draw, n, order)
            g, p, w = _score(draw, chosen, kept)
            fo, fn = _focal_score(draw, chosen, kept)
            focal_ok, focal_n = focal_ok + fo, focal_n + fn
            good, pairs, posed, wrong = good + g, pairs + n * (n - 1) // 2, posed + p, wrong + w
            by_kind[kinds[scene]][0] += g
            by_kind[kinds[scene]][1] += n * (n - 1) // 2
            all_posed += p == n
        rot, wrong_share = good / pairs, wrong / max(posed, 1)
        print(f"{label:<34} {100 * rot:7.1f} {100 * all_posed / len(draws):9.1f} {posed:6d} "
              f"{wrong:6d} {100 * wrong_share:7.1f} {100 * (rot - wrong_share):6.1f} "
              f"{100 * focal_ok / max(focal_n, 1):6.1f}  "
              + "  ".join(f"{100 * g / max(t, 1):12.1f}" for g, t in by_kind.values()))


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("runs/sfm_tuning.jsonl"))
    parser.add_argument("--n-views", type=int, nargs="+", default=[3, 5, 8])
    parser.add_argument("--draws", type=int, default=1)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--features", choices=features.NAMES, default="sift",
                        help="features conf whose matches the strategies map; with --summary, whose checks "
                        "conf is the base of the variants (default: sift)")
    parser.add_argument("--summary", action="store_true", help="summarise an existing --out file")
    args = parser.parse_args()
    if args.summary:
        summary(args.out, args.features)
    else:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        collect(args.out, args.n_views, args.draws, args.seed, args.features)
