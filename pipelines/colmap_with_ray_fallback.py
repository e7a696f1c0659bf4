"""An existing COLMAP workspace (database.db + images/, optionally sparse/N models) -> a complete model:
the images COLMAP did not register are placed from the learned prediction, aligned to the model, then
refined by bundle adjustment on the workspace's matches (stages 3-5 of ``rayinit run``: match guidance,
the two-view start, the choice of start, ``--unsupported``). The workspace is only read.

    .venv/bin/python pipelines/colmap_with_ray_fallback.py WORKSPACE OUT_DIR [--model PATH]

Without a model under WORKSPACE/sparse, incremental mapping is run on the database first. Image names
in the database must be plain file names in WORKSPACE/images (COLMAP's default layout); keypoints are
used as COLMAP stored them, so the images are read as they are (no EXIF rotation, no downscaling).
The workspace's own features and matches are used, whatever made them (COLMAP's SIFT, or learned ones
written by hloc or ``rayinit.stages.sfm.features``): this recipe extracts none, so it has no --features
option. Exit codes and clean-up as ``rayinit run`` (``rayinit.cli.guarded``, ``rayinit.workspace.session``,
``rayinit.stages.export.confidence.verdict``: 3 where no pose is supported).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from rayinit import cli, run
from rayinit.record import Record
from rayinit.stages import images, sfm
from rayinit.stages.export import confidence
from rayinit.workspace import session, tidy


def main(workspace: Path, out: Path, model: str = "default", overwrite: bool = False,
         unsupported: str = "drop", seed: int = 0, threads: int | None = None) -> dict:
    """The workspace completed into OUT (the layout of ``rayinit run``); returns the report (report.json)."""
    workspace = Path(workspace)
    if not (workspace / "database.db").is_file() or not (workspace / "images").is_dir():
        raise FileNotFoundError(f"{workspace}: expected database.db and images/ (a COLMAP workspace)")
    tidy(out)
    conf = run.configure("default", mode="auto", sfm_strategy=None, refine_poses=True, model=model,
                         method="diffusion", samples=1, device="cpu", seed=seed, guidance="final", steps=None,
                         features=None, unsupported=unsupported, threads=threads, overwrite=overwrite)
    t_start = time.perf_counter()
    with session() as work:
        image_set = images.main(images.confs["colmap"], workspace / "images", work / "images")  # 1
        result = sfm.from_workspace(conf["sfm"], image_set, workspace, work / "sfm")  # 2: the workspace's
        record = Record({"options": {"unsupported": unsupported}}).merged(result.record)
        solution = result.solution
        if not result.complete:  # 3: the learned fallback for the rest, 4: refined, the start chosen
            solution, placed = run.place_and_refine(conf, image_set, result, work, threads=threads)
            record = record.merged(placed)
        record = record.merged(Record(timings={"total": time.perf_counter() - t_start}))
        return run.write_outputs(conf, solution, image_set, record, out)  # 5


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("workspace", type=Path, help="COLMAP workspace: database.db, images/, sparse/")
    parser.add_argument("out", type=Path, help="output folder (the layout of rayinit run)")
    parser.add_argument("--model", default="default", help="learned model name or file (default: default)")
    parser.add_argument("--unsupported", choices=confidence.POLICIES, default="drop",
                        help="poses without support: drop (default) leaves them out, keep writes them")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--threads", type=int, default=None, metavar="N",
                        help="threads of pycolmap, Ceres, torch (as rayinit run; 1: byte-identical outputs)")
    parser.add_argument("--overwrite", action="store_true")
    args = parser.parse_args()
    cli.setup_logging()

    def command() -> int:
        report = main(args.workspace, args.out, args.model, args.overwrite, args.unsupported, args.seed,
                      args.threads)
        print(run.summary_line(report, str(args.out)))
        return confidence.verdict(parser.prog, report, args.out)

    cli.exit_command(parser.prog, cli.guarded(parser.prog, command))
