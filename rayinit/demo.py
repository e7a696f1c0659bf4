"""``rayinit demo``: the built-in example, end to end, with no data to download.

Renders two synthetic scenes with exact cameras and runs the whole ``rayinit run`` pipeline on each:

1. 24 textured turntable views (15 deg apart): SfM registers them; the poses are compared with
   the rendered cameras, the COLMAP model written is read back through pycolmap, and OpenCV SIFT matches
   between neighbouring views are checked against its cameras (epipolar error);
2. three wide-baseline views, where SfM fails and the cameras come from the shipped ray model
   (the learned fallback); its accuracy is printed as measured, whatever it is.

The demo passes when case 1 is exact (rotation@15 = 100%, epipolar median < 1 px) and case 2
writes a valid output. It prints where the outputs (transforms.json, sparse/0, cameras.png) are.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from rayinit import run as run_stage
from rayinit import synth
from rayinit.epipolar import epipolar_errors, opencv_sift_matches
from rayinit.io import read_scene
from rayinit.metrics import evaluate_cameras

SFM_SEED = 4  # a richly textured object: SfM registers its turntable views
FALLBACK_SEED = 11


def register(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the ``demo`` sub-command."""
    parser = subparsers.add_parser(
        "demo", help="run the built-in example end to end and check the result",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("-o", "--output", metavar="DIR", default=None,
                        help="output folder (default: out/demo-<date>-<time>, never an existing one)")
    parser.add_argument("--model", default="default", help="ray model for the fallback (default: shipped)")
    parser.add_argument("--size", type=int, default=320, help="image side in pixels (default 320)")
    parser.set_defaults(func=run)
    return parser


def run(args: argparse.Namespace) -> int:
    out = Path(args.output) if args.output else Path("out") / time.strftime("demo-%Y%m%d-%H%M%S")
    return 0 if main(out, model=args.model, size=args.size)["ok"] else 1


def _accuracy(out_dir: Path, truth_dir: Path) -> dict:
    """Pose accuracy of the pipeline output against the rendered cameras (same image order)."""
    pred, truth = read_scene(out_dir / "transforms.json"), read_scene(truth_dir / "transforms.json")
    if pred.names != truth.names:
        raise ValueError(f"output images {pred.names} differ from the rendered ones {truth.names}")
    return evaluate_cameras(pred.cameras.R, pred.cameras.t, truth.cameras.R, truth.cameras.t)


def _epipolar_medians(out_dir: Path) -> list[float]:
    """Median epipolar error (px) of OpenCV SIFT matches between neighbouring views under OUT/sparse/0."""
    scene = read_scene(out_dir / "sparse" / "0", image_root=out_dir / "images")
    medians = []
    for i in range(len(scene)):
        j = (i + 1) % len(scene)
        errors = epipolar_errors(scene, i, j, matches=opencv_sift_matches(scene.images[i], scene.images[j]))
        if len(errors) >= 12:
            medians.append(float(np.median(errors)))
    return medians


def main(out_dir: Path, model: str = "default", size: int = 320) -> dict:
    """Render, run the pipeline on both cases, check and print; return the figures (``ok`` if passed)."""
    t0 = time.perf_counter()
    out_dir = Path(out_dir)
    run_stage.setup_logging(quiet=True)
    (sfm_scene,) = synth.main(out_dir / "scenes" / "turntable", 1, 24, SFM_SEED, size=size, rig="turntable")
    (wide_scene,) = synth.main(out_dir / "scenes" / "wide", 1, 3, FALLBACK_SEED, size=size, rig="sphere")

    print("\n[1/2] 24 turntable views, auto mode (SfM first)")
    report = run_stage.main(sfm_scene / "images", out_dir / "sfm_case", mode="auto", model=model)
    sources = [im["source"] for im in report["images"]]
    acc = _accuracy(out_dir / "sfm_case", sfm_scene)
    medians = _epipolar_medians(out_dir / "sfm_case")
    print(f"  sources: {', '.join(sorted(set(sources)))}; rotation@15 {acc['rot@15']:.0%}, "
          f"centre@0.1 {acc['cc@0.1']:.0%}, median rotation error {np.median(acc['rot_errors']):.2f} deg")
    if medians:
        print(f"  COLMAP model read back by pycolmap; epipolar error on {len(medians)} neighbouring pairs: "
              f"median {np.median(medians):.2f} px, worst {max(medians):.2f} px")
    sfm_ok = sources.count("sfm") == len(sources) and acc["rot@15"] == 1.0
    sfm_ok = sfm_ok and bool(medians) and max(medians) < 1.0

    print("\n[2/2] 3 wide-baseline views, auto mode (SfM fails -> learned ray model)")
    report = run_stage.main(wide_scene / "images", out_dir / "fallback_case", mode="auto", model=model,
                            unsupported="keep")  # the model's accuracy on every view
    sources = [im["source"] for im in report["images"]]
    acc_wide = _accuracy(out_dir / "fallback_case", wide_scene)
    print(f"  sources: {', '.join(sources)}; rotation@15 {acc_wide['rot@15']:.0%}, "
          f"median rotation error {np.median(acc_wide['rot_errors']):.1f} deg (model: {model})")

    ok = sfm_ok and len(sources) == 3
    print(f"\n{'OK' if ok else 'FAILED'} in {time.perf_counter() - t0:.1f} s; outputs in {out_dir}/"
          "{sfm_case,fallback_case}: transforms.json, sparse/0, cameras.png, cameras.html, report.json")
    return {"ok": ok, "sfm_accuracy": acc, "epipolar_medians": medians, "fallback_accuracy": acc_wide,
            "out": str(out_dir)}
