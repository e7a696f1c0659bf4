"""A scene with known cameras -> run rayinit on a subset of its views and print the accuracy.

    .venv/bin/python pipelines/evaluate_scene.py SCENE [--views 8] [--stride 6] [--start 0] [--mode auto]
        [--model PATH] [--no-refine] [--output DIR]

SCENE: anything ``rayinit convert`` reads (transforms.json, a COLMAP model or workspace, an LLFF folder,
a cameras.json scene such as shared/data/train_real/*). The views are ``start, start + stride, ...``
(stride 0: spread evenly over the sequence); the scene's masks, if any, give the object boxes.
Printed: per image its source, the median relative-rotation error of its pairs with the other views and
its focal error (|f / f_true - 1|), then rotation accuracy @5/15/30 deg and camera-centre accuracy
@0.05/0.1 (CO3D protocol, ``rayinit.metrics.evaluate_cameras``); images without a pose count as
failures. Exit codes and clean-up as ``rayinit run`` (``rayinit.cli.guarded``,
``rayinit.workspace.session``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from rayinit import cli, run, workspace
from rayinit.benchmark import focal_errors, read_posed, stage_views
from rayinit.data.scene_dataset import masks_beside
from rayinit.io import read_scene
from rayinit.metrics import evaluate_cameras, pair_indices
from rayinit.stages.sfm import features


def pick(n: int, views: int, stride: int, start: int) -> list[int]:
    if stride <= 0:
        return sorted({int(round(x)) for x in np.linspace(start, n - 1, min(views, n - start))})
    return list(range(start, n, stride))[:views]


def main(scene_path: Path, views: int = 8, stride: int = 0, start: int = 0, output: Path | None = None,
         **options) -> dict:
    scene = read_scene(scene_path)
    folder = Path(scene_path)
    scene.masks = masks_beside(folder if folder.is_dir() else folder.parent, scene)
    idx = pick(len(scene), views, stride, start)
    names = [scene.images[i].name for i in idx]
    with workspace.session() as tmp:
        images, masks = stage_views(scene, idx, tmp)
        out = Path(output) if output is not None else tmp / "out"
        report = run.main(images, out, masks=masks, **options)
        R, t, K, valid = read_posed(out, names)
    gt = scene.cameras.subset(idx)
    metrics = evaluate_cameras(R, t, gt.R, gt.t, valid=valid)
    focal = focal_errors(K, gt.K, valid)
    sources = {r["name"]: r["source"] for r in report["images"]}
    pi, pj = pair_indices(len(idx))
    print(f"{'image':<28} {'source':<8} {'median rel. rotation error':>27} {'focal error':>12}")
    for k, name in enumerate(names):
        err = metrics["rot_errors"][(pi == k) | (pj == k)]
        f = "-" if focal[k] is None else f"{100 * focal[k]:.1f} %"
        print(f"{name:<28} {sources.get(name, 'none'):<8} {np.median(err):>23.2f} deg {f:>12}")
    print(" ".join(f"{key} {metrics[key]:.2f}" for key in ("rot@5", "rot@15", "rot@30", "cc@0.05", "cc@0.1"))
          + f" ({metrics['n_valid']}/{metrics['n_cameras']} posed, {report['timings']['total']:.1f} s)")
    return {"metrics": metrics, "report": report, "names": names, "focal_errors": focal}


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
    parser.add_argument("--features", choices=features.NAMES, default=None, help=features.HELP)
    parser.add_argument("--output", type=Path, default=None, help="keep the outputs here")
    args = parser.parse_args()
    run.setup_logging(quiet=True)

    def command() -> None:
        main(args.scene, args.views, args.stride, args.start, args.output, mode=args.mode, model=args.model,
             refine_poses=args.refine, samples=args.samples, features=args.features)

    cli.exit_command(parser.prog, cli.guarded(parser.prog, command))
