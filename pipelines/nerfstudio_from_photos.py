"""Photos -> a folder nerfstudio / gsplat train on: SfM first, the learned prediction for what SfM misses,
bundle adjustment where the photos match; the poses without support left out.

    .venv/bin/python pipelines/nerfstudio_from_photos.py PHOTOS_DIR OUT_DIR [--model PATH] [--bboxes FILE]
        [--features NAME] [--unsupported drop|keep] [--seed S]
    ns-train splatfacto --data OUT_DIR          # or: ns-train nerfacto --data OUT_DIR

``rayinit run PHOTOS_DIR -o OUT_DIR`` (auto mode, default options) written out stage by stage: the same
stage calls (``rayinit.stages``), so the same cameras (a test asserts it); without ``rayinit run``'s
other modes and options. Exit codes and clean-up as ``rayinit run`` (``rayinit.cli.guarded``,
``rayinit.workspace.session``): Ctrl-C (130) and SIGTERM (143) remove the work folder and any partial
output, bad input is one line (2).
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from rayinit import cli, workspace
from rayinit.solution import Solution
from rayinit.stages import confidence, export, fallback, features, images, refine, sfm

log = logging.getLogger("rayinit")


def main(photos: Path, out: Path, model: str = "default", bboxes: Path | None = None,
         overwrite: bool = False, features_name: str | None = None, unsupported: str = "drop",
         seed: int = 0, camera: str = "auto") -> Solution:
    workspace.tidy(out)
    with workspace.session() as work:
        image_set = images.main({**images.confs["default"], "camera": camera}, photos, work / "images",
                                bboxes=bboxes)  # 1
        name = features_name or features.default_for(len(image_set))
        sfm_conf = {**sfm.confs["default"], "features": name, "seed": seed}
        image_set, result, _ = sfm.main_with_focal_retry(sfm_conf, image_set, work)  # 2: features, SfM
        solution, report = result.solution, {}
        if not result.complete:  # 3: the learned fallback for the rest, 4: refined, the start chosen
            matches = {**sfm.confs["matches_only"], "features": name}
            conf = {**fallback.confs["default"], "model": model, "seed": seed, "matches": matches}
            starts = fallback.main(conf, image_set, result, work, report, {})
            solution = refine.main(refine.confs["default"], starts, image_set, work, report, {})
        levels, write = confidence.main(unsupported, solution, image_set.names)  # 5: confidence, outputs
        export.main(export.confs["default"], solution, image_set, out, report=report, overwrite=overwrite,
                    write=write, levels=levels)
    return solution


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("photos", type=Path)
    parser.add_argument("out", type=Path)
    parser.add_argument("--model", default="default", help="learned model name or file (default: default)")
    parser.add_argument("--bboxes", type=Path, default=None, help="object boxes (see rayinit run --help)")
    parser.add_argument("--features", choices=features.NAMES, default=None, help=features.HELP)
    parser.add_argument("--unsupported", choices=confidence.POLICIES, default="drop",
                        help="poses without support: drop (default) leaves them out, keep writes them")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--camera", choices=images.CAMERA_MODES, default="auto",
                        help="which images share a camera (see rayinit run --help; default auto)")
    parser.add_argument("--overwrite", action="store_true")
    args = parser.parse_args()
    cli.setup_logging()

    def command() -> None:
        sol = main(args.photos, args.out, args.model, args.bboxes, args.overwrite, args.features,
                   args.unsupported, args.seed, args.camera)
        counts = {s: sol.sources.count(s) for s in ("sfm", "rays+ba", "rays")}
        sources = ", ".join(f"{c} {s}" for s, c in counts.items() if c)
        print(f"{len(sol)} images ({sources}), {len(sol.points)} points -> {args.out}")
        print(f"next: ns-train splatfacto --data {args.out}")

    sys.exit(cli.guarded(parser.prog, command))
