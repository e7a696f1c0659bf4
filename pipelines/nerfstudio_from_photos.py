"""Photos -> a folder nerfstudio / gsplat train on: SfM first, the learned prediction for what SfM misses,
bundle adjustment where the photos match.

    .venv/bin/python pipelines/nerfstudio_from_photos.py PHOTOS_DIR OUT_DIR [--model PATH] [--bboxes FILE]
        [--features NAME]
    ns-train splatfacto --data OUT_DIR          # or: ns-train nerfacto --data OUT_DIR

The same as ``rayinit run PHOTOS_DIR -o OUT_DIR``, written out stage by stage, with its exit codes and
clean-up (``rayinit.cli.guarded``, ``rayinit.workspace.session``): Ctrl-C (130) and SIGTERM (143) remove
the work folder and any partial output, bad input is one line (2).
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from rayinit import cli, run, workspace
from rayinit.solution import Solution
from rayinit.stages import align, export, features, images, refine, sfm

log = logging.getLogger("rayinit")


def main(photos: Path, out: Path, model: str = "default", bboxes: Path | None = None,
         overwrite: bool = False, features_name: str | None = None) -> Solution:
    workspace.tidy(out)
    with workspace.session() as work:
        image_set = images.main(images.confs["default"], photos, work / "images", bboxes=bboxes)
        conf = {**sfm.confs["default"], "features": features_name or features.default_for(len(image_set))}
        log.info("[sfm] %s features, matching every pair, mapping ...", conf["features"])
        result = sfm.main(conf, image_set, work / "sfm")  # features, matches, mapping
        solution = result.solution
        if not result.complete:  # place the rest from the learned prediction, then refine them
            log.info("[rays] placing %d image(s) from the learned prediction ...",
                     len(image_set) - result.n_registered)
            predictions = run.predict(image_set, model=model)
            partial = solution if result.n_registered >= 2 else None
            solution = refine.place_and_refine(align.confs["default"], refine.confs["default"], predictions,
                                               image_set, result.database, partial, work)
        export.main(export.confs["default"], solution, image_set, out, overwrite=overwrite)
    return solution


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("photos", type=Path)
    parser.add_argument("out", type=Path)
    parser.add_argument("--model", default="default", help="learned model name or file (default: default)")
    parser.add_argument("--bboxes", type=Path, default=None, help="object boxes (see rayinit run --help)")
    parser.add_argument("--features", choices=features.NAMES, default=None, help=features.HELP)
    parser.add_argument("--overwrite", action="store_true")
    args = parser.parse_args()
    run.setup_logging()

    def command() -> None:
        sol = main(args.photos, args.out, args.model, args.bboxes, args.overwrite, args.features)
        counts = {s: sol.sources.count(s) for s in ("sfm", "rays+ba", "rays")}
        sources = ", ".join(f"{c} {s}" for s, c in counts.items() if c)
        print(f"{len(sol)} images ({sources}), {len(sol.points)} points -> {args.out}")
        print(f"next: ns-train splatfacto --data {args.out}")

    sys.exit(cli.guarded(parser.prog, command))
