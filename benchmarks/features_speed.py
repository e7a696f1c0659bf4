"""Seconds per image to extract and per pair to match, and matches per pair, for every features conf
of ``rayinit.stages.sfm.features`` (and variants of LightGlue's early stopping and point pruning) on N photos.

    OMP_NUM_THREADS=2 .venv/bin/python benchmarks/features_speed.py [--scene ../shared/data/fox] [--n 8]
        [--threads 2] [--json runs/features_speed.json]

The N frames are spread evenly over the scene. Each conf runs on the processing copies ``rayinit run``
makes (``rayinit.stages.images``, default conf); SIFT is pycolmap's extraction and exhaustive matching with
verification (its matching seconds include the verification). Verified inliers are pycolmap's two-view
verification of the raw matches with the run's options. Models are loaded before timing.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

# conf name -> changes to it (per part: "extractor", "matcher"; or the conf's own keys): LightGlue with
# early stopping (depth) / point pruning (width) off or on, smaller budgets
SMALL = {"extractor": {"max_keypoints": 1024}, "max_size": 640}
VARIANTS = {
    "sift": {},
    "xfeat-mnn": {},
    "xfeat-lighterglue": {},
    "xfeat-lighterglue, no early stopping": {"matcher": {"depth_confidence": -1}},
    "xfeat-lighterglue, no pruning": {"matcher": {"width_confidence": -1}},
    "xfeat-lighterglue, 1024 keypoints at 640 px": SMALL,
    "aliked-lightglue": {},
    "aliked-lightglue, 1024 keypoints at 640 px": SMALL,
    "disk-lightglue": {},
    "disk-lightglue, 1024 keypoints at 640 px": SMALL,
}


def changed(conf: dict, change: dict) -> dict:
    """``conf`` with ``change`` applied (its "extractor" and "matcher" dicts merged into the conf's)."""
    out = {**conf, **{k: v for k, v in change.items() if k not in ("extractor", "matcher")}}
    for part in ("extractor", "matcher"):
        if part in change:
            out[part] = {**conf[part], **change[part]}
    return out


def verified_inliers(database: Path) -> list[int]:
    import pycolmap

    db = pycolmap.Database.open(str(database))
    try:
        return [len(g.inlier_matches) for g in db.read_two_view_geometries()[1]]
    finally:
        db.close()


def measure(label: str, image_set, work: Path, threads: int) -> dict | None:
    from rayinit import verification
    from rayinit.stages import sfm
    from rayinit.stages.sfm import features

    base = label.split(",")[0]
    if base not in features.confs:
        return None
    if missing := features.missing_packages(base):
        return {"label": label, "skipped": f"needs {', '.join(missing)}"}
    conf = {**sfm.confs["default"], "num_threads": threads, "features": base}
    db = work / f"{len(list(work.glob('*.db')))}.db"
    n_pairs = len(image_set) * (len(image_set) - 1) // 2
    if features.confs[base]["extractor"] is None:
        t = features.main(conf, image_set, db)
        return {"label": label, "s_per_image": t["extraction"] / len(image_set),
                "s_per_pair": t["matching"] / n_pairs, "raw_per_pair": None,
                "inliers_per_pair": float(np.sum(verified_inliers(db))) / n_pairs}
    spec = changed(features.confs[base], VARIANTS[label])
    name = f"_speed_{label}"
    features.confs[name] = spec
    try:
        features._model(name)  # loaded before timing
        t = features.learned_matches(name, conf, image_set, db)
        raw = _raw_matches(db)
        verification.verify(conf, db)
    finally:
        del features.confs[name]
        features._MODELS.pop(name, None)
    inliers = float(np.sum(verified_inliers(db)))
    return {"label": label, "s_per_image": t["extraction"] / len(image_set),
            "s_per_pair": t["matching"] / n_pairs, "raw_per_pair": raw / n_pairs,
            "inliers_per_pair": inliers / n_pairs}


def _raw_matches(database: Path) -> int:
    import pycolmap

    db = pycolmap.Database.open(str(database))
    try:
        return int(sum(len(m) for m in db.read_all_matches()[1]))
    finally:
        db.close()


def main(scene: Path, n: int, threads: int) -> list[dict]:
    from rayinit.io import read_scene
    from rayinit.stages import images

    frames = read_scene(scene).images
    pick = sorted({int(round(x)) for x in np.linspace(0, len(frames) - 1, n)})
    rows = []
    with tempfile.TemporaryDirectory(prefix="rayinit-fspeed-") as tmp:
        tmp = Path(tmp)
        (tmp / "images").mkdir()
        for i in pick:
            os.symlink(frames[i].absolute(), tmp / "images" / frames[i].name)
        image_set = images.main(images.confs["default"], tmp / "images", tmp / "work")
        for label in VARIANTS:
            t0 = time.perf_counter()
            row = measure(label, image_set, tmp, threads)
            if row is None:
                continue
            row["total_s"] = time.perf_counter() - t0
            rows.append(row)
            print(json.dumps(row), flush=True)
    return rows


def table(rows: list[dict], n: int) -> str:
    pairs = n * (n - 1) // 2
    lines = [f"| conf | s / image | s / pair | raw matches / pair | verified inliers / pair | N = {n} "
             f"({pairs} pairs) s |", "|---|---:|---:|---:|---:|---:|"]
    for r in rows:
        if "skipped" in r:
            lines.append(f"| {r['label']} | - | - | - | - | not run: {r['skipped']} |")
            continue
        raw = "-" if r["raw_per_pair"] is None else f"{r['raw_per_pair']:.0f}"
        lines.append(f"| {r['label']} | {r['s_per_image']:.2f} | {r['s_per_pair']:.2f} | {raw} | "
                     f"{r['inliers_per_pair']:.0f} | {r['s_per_image'] * n + r['s_per_pair'] * pairs:.1f} |")
    return "\n".join(lines)


if __name__ == "__main__":
    fmt = argparse.RawDescriptionHelpFormatter
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=fmt)
    parser.add_argument("--scene", type=Path, default=REPO.parent / "shared" / "data" / "fox")
    parser.add_argument("--n", type=int, default=8)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--json", type=Path, default=REPO / "runs" / "features_speed.json")
    args = parser.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    result = main(args.scene, args.n, args.threads)
    print(table(result, args.n))
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps({"scene": str(args.scene), "n": args.n, "threads": args.threads,
                                     "cores": os.cpu_count(), "rows": result}, indent=1) + "\n")
