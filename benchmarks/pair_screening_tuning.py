"""What chance gives a verified pair, measured on the *training* scenes: the data the pair screening of
``rayinit.verification.screen_pairs`` (the a-contrario test and the same-view rule) was tuned on.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/pair_screening_tuning.py --out runs/screening.jsonl
    .venv/bin/python benchmarks/pair_screening_tuning.py --out runs/screening.jsonl --summary

Each draw puts views of two training scenes and one image of random noise into one folder (4 + 3 + 1
images), extracts and matches every pair with a features conf and verifies them as ``rayinit run``
does, before any screening. A pair of one scene is "right" where the relative rotation of its verified
inliers (essential matrix under the known intrinsics) is within 10 deg of the truth, else "wrong"; a
pair across the scenes or with the noise image is "chance". One JSON line per pair with what the
screening reads (match and inlier counts, configuration, the inliers' extent in each image, their
displacement) and the label. ``--summary`` replays the screening with its default and with variants
of the threshold and prints, per features conf, how many right, wrong and chance pairs each keeps.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
from pathlib import Path

import numpy as np
import pycolmap
from PIL import Image

from rayinit import benchmark, two_view, verification
from rayinit.data.splits import load_split
from rayinit.database import UNINFORMATIVE, PairMatches, read
from rayinit.io import read_scene
from rayinit.metrics import rotation_angle_deg
from rayinit.stages import images, sfm
from rayinit.stages.sfm import features


def _noise_image(path: Path, rng: np.random.Generator) -> None:
    w, h = rng.choice([(640, 480), (480, 640), (800, 600), (1024, 768)])
    Image.fromarray(rng.integers(0, 255, (h, w, 3), dtype=np.uint8)).save(path, quality=90)


def _stage(folder: Path, scenes: list, picks: list[tuple[int, list[int]]], rng) -> list[tuple[int, int]]:
    """Links to the picked views (scene index, view ids) and one noise image in ``folder``; returns the
    (scene index or -1 for noise, view id) of each file in sorted name order."""
    folder.mkdir(parents=True)
    owner = {}
    for s, ids in picks:
        for i in ids:
            src = scenes[s].images[i]
            name = f"s{s:02d}_{i:04d}{src.suffix.lower()}"
            os.symlink(src.absolute(), folder / name)
            owner[name] = (s, i)
    _noise_image(folder / "zz_noise.jpg", rng)
    owner["zz_noise.jpg"] = (-1, -1)
    return [owner[n] for n in sorted(owner)]


def _extent(points: np.ndarray) -> list[float]:
    """Width and height of the box that holds the points (pixels)."""
    if len(points) == 0:
        return [0.0, 0.0]
    return (points.max(0) - points.min(0)).round(1).tolist()


def pair_rows(image_set, database: Path, owners, scenes) -> list[dict]:
    """One record per matched pair of the database (module docstring)."""
    contents = read(database, image_set, putative=True)
    sizes = [im.work_size for im in image_set]
    rows = []
    for pair_id, putative in contents.putative.items():
        a, b = pycolmap.pair_id_to_image_pair(pair_id)
        i, j = contents.index[a], contents.index[b]
        inliers, config = contents.verified.get(pair_id, (np.zeros((0, 2), int), "NONE"))
        pi, pj = contents.keypoints[a][inliers[:, 0]], contents.keypoints[b][inliers[:, 1]]
        qi, qj = contents.keypoints[a][putative[:, 0]], contents.keypoints[b][putative[:, 1]]
        norm_i, norm_j = pi / np.array(sizes[i]), pj / np.array(sizes[j])
        still = float(np.median(np.linalg.norm(norm_i - norm_j, axis=1))) if len(pi) else None
        (si, vi), (sj, vj) = owners[i], owners[j]
        row = {"i": i, "j": j, "scene_i": si, "scene_j": sj, "n": len(putative), "k": len(inliers),
               "config": config, "size_i": list(sizes[i]), "size_j": list(sizes[j]),
               "extent_i": _extent(pi), "extent_j": _extent(pj), "putative_extent_i": _extent(qi),
               "putative_extent_j": _extent(qj), "still": still, "error_deg": None}
        if si == sj and si >= 0 and len(pi) >= 8:
            row["error_deg"] = _rotation_error(image_set, scenes[si], (i, vi), (j, vj), pi, pj, config)
        row["label"] = ("chance" if si != sj or si < 0 else
                        "right" if row["error_deg"] is not None and row["error_deg"] <= 10 else "wrong")
        rows.append(row)
    return rows


def _rotation_error(image_set, scene, first, second, pi, pj, config) -> float | None:
    """Relative-rotation error (deg) of the pair's inliers' essential matrix under the known intrinsics
    (work pixels), None where no relative pose is found."""
    (i, vi), (j, vj) = first, second
    K = np.zeros((len(image_set), 3, 3))
    for idx, view in ((i, vi), (j, vj)):
        s = image_set[idx].scale
        K[idx] = np.diag([1 / s[0], 1 / s[1], 1.0]) @ scene.cameras.K[view]
    pair = PairMatches(i, j, pi, pj, True, "CALIBRATED")
    rel = two_view.relative_poses([pair], K, {"min_inliers": 8})
    if not rel:
        return None
    R = scene.cameras.R
    return round(float(rotation_angle_deg(rel[0].R @ (R[vj] @ R[vi].T).T)), 3)


def collect(out: Path, draws: int, features_name: str, seed: int) -> None:
    done = set()
    if out.is_file():
        done = {(r["features"], r["draw"]) for r in map(json.loads, out.read_text().splitlines())}
    folders = load_split("train_real").train
    scenes = [read_scene(f) for f in folders]
    with open(out, "a") as log:
        for d in range(draws):
            if (features_name, d) in done:
                continue
            rng = np.random.default_rng([seed, d])
            a, b = rng.choice(len(scenes), 2, replace=False).tolist()
            picks = [(a, benchmark.draw_views(len(scenes[a]), 4, seed, a, d)),
                     (b, benchmark.draw_views(len(scenes[b]), 3, seed, b, d))]
            with tempfile.TemporaryDirectory(prefix="rayinit-screen-") as tmp:
                work = Path(tmp)
                owners = _stage(work / "input", scenes, picks, rng)
                image_set = images.main({**images.confs["default"], "camera": "per-image"}, work / "input",
                                        work / "work")
                conf = {**sfm.confs["default"], "num_threads": 1, "features": features_name}
                database = work / "database.db"
                features.extract(conf, image_set, database)
                features.verified(conf, database)  # not screened
                rows = pair_rows(image_set, database, owners, scenes)
            for row in rows:
                record = {"features": features_name, "draw": d, "scene_a": folders[a].name,
                          "scene_b": folders[b].name, **row}
                log.write(json.dumps(record) + "\n")
            log.flush()
            counts = {k: sum(r["label"] == k for r in rows) for k in ("right", "wrong", "chance")}
            print(features_name, d, folders[a].name, folders[b].name, counts, flush=True)


def summary(out: Path) -> None:
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    for name in sorted({r["features"] for r in rows}):
        mine = [r for r in rows if r["features"] == name and r["config"] not in ("NONE", *UNINFORMATIVE)]
        total = {k: sum(r["label"] == k for r in mine) for k in ("right", "wrong", "chance")}
        print(f"\n{name}: {len({r['draw'] for r in mine})} draws, verified pairs of a pose-bearing geometry "
              f"(>= 10 inliers) before screening: {total}")
        print(f"{'rule':<44} {'right kept':>10} {'wrong kept':>10} {'chance kept':>11}")
        base = features.screening_rule(name)
        variants = {"no screening": None, f"default ({base['max_log10_nfa']:g})": {}}
        variants |= {f"max_log10_nfa={v:g}": {"max_log10_nfa": v}
                     for v in (-40.0, -30.0, -25.0, -20.0, -15.0, -10.0, -5.0, 0.0, 2.0, 5.0)}
        variants |= {f"region=image, max_log10_nfa={v}": {"max_log10_nfa": v, "region": "image"}
                     for v in (-5.0, 0.0)}
        variants |= {f"min_inlier_ratio={v}": {"min_inlier_ratio": v, "max_log10_nfa": float("inf")}
                     for v in (0.1, 0.2, 0.3)}
        variants |= {f"min_motion={v}": {"min_motion": v} for v in (0.0, 0.005, 0.01, 0.02)}
        for label, change in variants.items():
            kept = {k: 0 for k in total}
            for r in mine:
                ok = change is None or verification.pair_verdict(
                    {**base, **change}, r["n"], r["k"], r["config"], r["size_i"], r["size_j"], r["extent_i"],
                    r["extent_j"], r["still"]) is None
                kept[r["label"]] += ok
            print(f"{label:<44} " + " ".join(f"{kept[k]:>{w}}/{total[k]:<4}" for k, w in
                                              (("right", 5), ("wrong", 5), ("chance", 6))))


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--draws", type=int, default=40)
    parser.add_argument("--features", nargs="+", default=["xfeat-lighterglue", "sift"])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--summary", action="store_true")
    args = parser.parse_args()
    if args.summary:
        summary(args.out)
    else:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        for name in args.features:
            collect(args.out, args.draws, name, args.seed)
