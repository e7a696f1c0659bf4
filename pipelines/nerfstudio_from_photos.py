"""Photos -> a folder nerfstudio / gsplat train on: SfM first, the learned prediction for what SfM misses,
bundle adjustment where the photos match; the poses without support left out.

    .venv/bin/python pipelines/nerfstudio_from_photos.py PHOTOS_DIR OUT_DIR [--model PATH] [--bboxes FILE]
        [--features NAME] [--camera auto|shared|per-image] [--unsupported drop|keep] [--seed S]
        [--threads N]
    ns-train splatfacto --data OUT_DIR          # or: ns-train nerfacto --data OUT_DIR

The recipe of ``rayinit run PHOTOS_DIR -o OUT_DIR`` (``rayinit.run.main``, auto mode) with the options a
NeRF user needs, and the ``ns-train`` command to run next where the outputs can be trained on. Exit codes
and clean-up as ``rayinit run`` (``rayinit.cli.guarded``, ``rayinit.stages.export.confidence.verdict``): 3
where no pose is supported by the photos (then no training command is printed), Ctrl-C (130) and SIGTERM (143)
remove the work folder and any partial output, bad input is one line (2).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from rayinit import cli, run
from rayinit.stages import images
from rayinit.stages.export import confidence
from rayinit.stages.sfm import features


def main(photos: Path, out: Path, model: str = "default", bboxes: Path | None = None,
         overwrite: bool = False, features_name: str | None = None, unsupported: str = "drop",
         seed: int = 0, camera: str = "auto", threads: int | None = None) -> dict:
    """``rayinit run`` in auto mode on PHOTOS_DIR into OUT_DIR; returns its report (report.json)."""
    return run.main(photos, out, model=model, bboxes=bboxes, overwrite=overwrite, features=features_name,
                    unsupported=unsupported, seed=seed, camera=camera, threads=threads)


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
    parser.add_argument("--threads", type=int, default=None, metavar="N",
                        help="threads of pycolmap, Ceres, torch (as rayinit run; 1: byte-identical outputs)")
    parser.add_argument("--overwrite", action="store_true")
    args = parser.parse_args()
    cli.setup_logging()
    prog = parser.prog

    def command() -> int:
        report = main(args.photos, args.out, args.model, args.bboxes, args.overwrite, args.features,
                      args.unsupported, args.seed, args.camera, args.threads)
        print(run.summary_line(report, str(args.out)))
        code = confidence.verdict(prog, report, args.out)
        if code == 0:
            print(f"next: ns-train splatfacto --data {args.out}")
        return code

    cli.exit_command(prog, cli.guarded(prog, command))
