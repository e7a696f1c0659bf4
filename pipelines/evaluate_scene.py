"""A scene with known cameras -> run rayinit on a subset of its views and print the accuracy.

    .venv/bin/python pipelines/evaluate_scene.py SCENE [--views 8] [--stride 6] [--start 0] [--mode auto]
        [--model PATH] [--no-refine] [--output DIR]

SCENE: anything ``rayinit convert`` reads (transforms.json, a COLMAP model or workspace, an LLFF folder,
a cameras.json scene such as shared/data/train_real/*). The views are ``start, start + stride, ...``
(stride 0: spread evenly over the sequence); the scene's masks, if any, give the object boxes.
Printed: per image its source and the median relative-rotation error of its pairs with the other
views, then rotation accuracy @5/15/30 deg and camera-centre accuracy @0.05/0.1 (CO3D protocol,
``rayinit.metrics.evaluate_cameras``); images without a pose count as failures.
"""

from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path

import numpy as np

from rayinit import run
from rayinit.io import read_scene, read_transforms
from rayinit.metrics import evaluate_cameras, pair_indices


def pick(n: int, views: int, stride: int, start: int) -> list[int]:
    if stride <= 0:
        return sorted({int(round(x)) for x in np.linspace(start, n - 1, min(views, n - start))})
    return list(range(start, n, stride))[:views]


def main(scene_path: Path, views: int = 8, stride: int = 0, start: int = 0, output: Path | None = None,
         **options) -> dict:
    scene = read_scene(scene_path)
    idx = pick(len(scene), views, stride, start)
    with tempfile.TemporaryDirectory(prefix="rayinit-eval-") as tmp:
        tmp = Path(tmp)
        (tmp / "images").mkdir()
        masks = None
        for i in idx:
            os.symlink(scene.images[i].absolute(), tmp / "images" / scene.images[i].name)
        if scene.masks is not None and all(scene.masks[i] is not None for i in idx):
            masks = tmp / "masks"
            masks.mkdir()
            for i in idx:
                mask = scene.masks[i]
                os.symlink(mask.absolute(), masks / f"{scene.images[i].stem}{mask.suffix}")
        out = Path(output) if output is not None else tmp / "out"
        report = run.main(tmp / "images", out, masks=masks, **options)
        result = read_transforms(out / "transforms.json")
    names = [scene.images[i].name for i in idx]
    gt = scene.cameras.subset(idx)
    R, t = np.tile(np.eye(3), (len(idx), 1, 1)), np.zeros((len(idx), 3))
    valid = np.zeros(len(idx), dtype=bool)
    for k, name in enumerate(result.names):
        j = names.index(name)
        R[j], t[j], valid[j] = result.cameras.R[k], result.cameras.t[k], True
    metrics = evaluate_cameras(R, t, gt.R, gt.t, valid=valid)
    sources = {r["name"]: r["source"] for r in report["images"]}
    pi, pj = pair_indices(len(idx))
    print(f"{'image':<28} {'source':<8} {'median rel. rotation error':>27}")
    for k, name in enumerate(names):
        err = metrics["rot_errors"][(pi == k) | (pj == k)]
        print(f"{name:<28} {sources.get(name, 'none'):<8} {np.median(err):>23.2f} deg")
    print(" ".join(f"{key} {metrics[key]:.2f}" for key in ("rot@5", "rot@15", "rot@30", "cc@0.05", "cc@0.1"))
          + f" ({metrics['n_valid']}/{metrics['n_cameras']} posed, {report['timings']['total']:.1f} s)")
    return {"metrics": metrics, "report": report, "names": names}


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("scene", type=Path)
    parser.add_argument("--views", type=int, default=8)
    parser.add_argument("--stride", type=int, default=0, help="0: spread the views evenly (default)")
    parser.add_argument("--start", type=int, default=0)
    parser.add_argument("--mode", choices=run.MODES, default="auto")
    parser.add_argument("--model", default="default")
    parser.add_argument("--refine", action=argparse.BooleanOptionalAction, default=True)
    parser.add_argument("--samples", type=int, default=1)
    parser.add_argument("--output", type=Path, default=None, help="keep the outputs here")
    args = parser.parse_args()
    run.setup_logging(quiet=True)
    main(args.scene, args.views, args.stride, args.start, args.output, mode=args.mode, model=args.model,
         refine_poses=args.refine, samples=args.samples)
