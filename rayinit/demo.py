"""``rayinit demo``: the built-in example, end to end on this machine, no data or weights needed.

Renders a synthetic scene with exact cameras (``rayinit synth``), converts its nerfstudio
transforms.json into a COLMAP model (``rayinit convert``), reads that model back through pycolmap,
and checks the cameras against the images: SIFT matches between neighbouring views must satisfy the
epipolar geometry of the cameras read back (median well under a pixel), and the poses must equal
the rendered ones.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from rayinit import convert, synth
from rayinit.epipolar import epipolar_errors, sift_matches
from rayinit.io import read_scene
from rayinit.metrics import evaluate_cameras

DEFAULT_SEED = 4  # a richly textured object: enough SIFT matches for the epipolar check


def register(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the ``demo`` sub-command."""
    parser = subparsers.add_parser(
        "demo", help="run the built-in example end to end and check the result",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("-o", "--output", metavar="DIR", default=None,
                        help="output folder (default: out/demo-<date>-<time>, never an existing one)")
    parser.add_argument("--views", type=int, default=12, help="number of views (default 12)")
    parser.add_argument("--seed", type=int, default=DEFAULT_SEED, help=f"scene seed (default {DEFAULT_SEED})")
    parser.add_argument("--size", type=int, default=320, help="image side in pixels (default 320)")
    parser.set_defaults(func=run)
    return parser


def run(args: argparse.Namespace) -> int:
    out = Path(args.output) if args.output else Path("out") / time.strftime("demo-%Y%m%d-%H%M%S")
    report = main(out, views=args.views, seed=args.seed, size=args.size)
    return 0 if report["ok"] else 1


def main(out_dir: Path, views: int = 12, seed: int = DEFAULT_SEED, size: int = 320) -> dict:
    """Render, convert, read back and check; print the figures and return them (``ok`` if all pass)."""
    if views < 3:
        raise ValueError(f"the demo needs at least 3 views, got {views}")
    t0 = time.perf_counter()
    (scene_dir,) = synth.main(out_dir / "scene", scenes=1, views=views, seed=seed, size=size, rig="turntable")
    model_dir = out_dir / "sparse" / "0"
    convert.main(scene_dir / "transforms.json", model_dir, image_root=scene_dir / "images")
    rendered = read_scene(scene_dir / "transforms.json")
    colmap = read_scene(model_dir, image_root=scene_dir / "images")

    pose = evaluate_cameras(colmap.cameras.R, colmap.cameras.t, rendered.cameras.R, rendered.cameras.t)
    max_rot = float(np.max(pose["rot_errors"]))
    pair_medians = []
    for i in range(views):
        j = (i + 1) % views
        matches = sift_matches(colmap.images[i], colmap.images[j], max_features=4000)
        errors = epipolar_errors(colmap, i, j, matches=matches)
        if len(errors) >= 12:
            pair_medians.append(float(np.median(errors)))
    ok = bool(pair_medians) and max(pair_medians) < 1.0 and max_rot < 1e-6
    print(f"rendered {views} views ({size} px, seed {seed}) -> {scene_dir}")
    print(f"COLMAP model written and read back by pycolmap -> {model_dir}")
    print(f"poses after the round trip: max relative-rotation error {max_rot:.2e} deg, "
          f"centre accuracy @0.1 {pose['cc@0.1']:.0%}")
    if pair_medians:
        print(f"epipolar check on {len(pair_medians)}/{views} neighbouring pairs with >= 12 SIFT inliers: "
              f"median {np.median(pair_medians):.2f} px, worst pair {max(pair_medians):.2f} px")
    else:
        print("epipolar check: no neighbouring pair had enough SIFT matches")
    print(f"{'OK' if ok else 'FAILED'} in {time.perf_counter() - t0:.1f} s; outputs in {out_dir}")
    return {"ok": ok, "pair_medians": pair_medians, "max_rot_error_deg": max_rot, "out": str(out_dir)}
