"""``rayinit convert SRC DST``: cameras between nerfstudio, instant-ngp, COLMAP, LLFF and cameras.json."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from rayinit.io import detect_kind, read_scene, write_scene
from rayinit.io.colmap import default_image_root
from rayinit.io.nerfstudio import default_ply_name
from rayinit.scene import Scene

DESCRIPTION = """\
Convert cameras between formats, losslessly for poses and intrinsics.

SRC (detected by its content):
  *.json / folder with transforms.json  nerfstudio or instant-ngp / NeRF-synthetic transforms.json
                                        (camera-to-world, OpenGL axes: +x right, +y up, +z back)
  cameras.json / folder with it         rayinit / train_real cameras.json (world-to-camera, OpenCV axes;
                                        K with the top-left pixel centre at (0, 0))
  folder with poses_bounds.npy          LLFF (rows follow the sorted names of images/)
  COLMAP model folder or workspace      cameras/images/points3D .bin or .txt, or <workspace>/sparse/0
DST:
  a path ending in .json                nerfstudio transforms.json (+ sparse_pc.ply when there are points)
  any other path                        a COLMAP model folder (binary; --text for .txt files)

Internally cameras are world-to-camera, OpenCV axes (+x right, +y down, +z forward), K in pixels with
the top-left pixel centre at (0.5, 0.5) (as COLMAP and nerfstudio). COLMAP image names are relative to
--image-root (default when writing: the folder holding all images; when reading: <workspace>/images if
it exists, else the model folder's parent). Existing outputs are kept unless --overwrite. DST may not be
SRC, hold it, lie inside a SRC folder, be the current folder, nor replace a file SRC reads (its images,
masks, points): refused before anything is written. A full disk or any failed write: exit 1, nothing
written; a COLMAP model is read back before it is moved into place.

Exit codes: 0 done, 1 the writing failed (a full disk), 2 bad input, 130 Ctrl-C, 143 SIGTERM.
"""


def register(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the ``convert`` sub-command."""
    parser = subparsers.add_parser(
        "convert", help="convert cameras between transforms.json, COLMAP, LLFF and cameras.json",
        description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("src", metavar="SRC", help="camera file or folder to read")
    parser.add_argument("dst", metavar="DST",
                        help="output: a .json path (transforms.json) or a COLMAP model folder")
    parser.add_argument("--overwrite", action="store_true", help="replace DST if it exists")
    parser.add_argument("--text", action="store_true", help="write a COLMAP text model instead of binary "
                        "(refused when an image name has spaces: that format cannot hold them)")
    parser.add_argument("--image-root", metavar="DIR", default=None,
                        help="folder COLMAP image names are relative to (reading and writing)")
    parser.set_defaults(func=run)
    return parser


def run(args: argparse.Namespace) -> int:
    main(args.src, args.dst, overwrite=args.overwrite, text=args.text, image_root=args.image_root)
    return 0


def _source_files(kind: str, where: Path, scene: Scene) -> list[Path]:
    """What reading the source touched: its camera file or model folder, images, masks and PLY."""
    files = [where, *scene.images, *(m for m in scene.masks or [] if m is not None)]
    if kind == "transforms":
        with open(where, "rb") as f:
            ply = json.load(f).get("ply_file_path")
        if isinstance(ply, str) and ply:
            files.append(where.parent / ply)
    return files


def check_destination(src: Path, dst: Path, kind: str, where: Path, scene: Scene) -> None:
    """ValueError unless writing DST (and the PLY beside a .json DST) leaves the source intact: DST may
    not be a file or folder the source reads, hold one, lie inside a source folder, or be (or hold) the
    current folder."""
    target = dst.resolve()
    targets = [target]
    if dst.suffix.lower() == ".json":
        targets.append(target.parent / default_ply_name(target))
    for folder in (p.resolve() for p in (src, where) if p.is_dir()):
        if folder in target.parents:
            raise ValueError(f"DST {dst} lies inside the source folder {folder}: choose another destination")
    given = {src.resolve(), where.resolve()}
    for path in (p.resolve() for p in (src, *_source_files(kind, where, scene))):
        for t in targets:
            if t == path:
                what = "is the source" if path in given else f"would replace {path}, which the source reads"
            elif t in path.parents:
                what = f"holds {path}, which the source reads"
            else:
                continue
            raise ValueError(f"DST {dst} {what}: choose another destination")
    cwd = Path.cwd().resolve()
    if target == cwd or target in cwd.parents:
        raise ValueError(f"DST {dst} is the current folder or holds it: choose another destination")


def main(
    src: str | os.PathLike, dst: str | os.PathLike, overwrite: bool = False, text: bool = False,
    image_root: str | os.PathLike | None = None,
) -> Scene:
    """Read SRC (any kind ``read_scene`` reads), write DST (.json: transforms.json, else a COLMAP model);
    print a one-line summary and return the Scene. ValueError for a DST that overlaps the source
    (``check_destination``), ``DiskFull`` / OSError where writing fails (nothing is left behind)."""
    src, dst = Path(src), Path(dst)
    kind, where = detect_kind(src)
    scene = read_scene(src, image_root=image_root if kind == "colmap" else None)
    check_destination(src, dst, kind, where, scene)
    missing = [path for path in scene.images if not Path(path).is_file()]
    if missing:
        hint = (" (COLMAP image names are relative to --image-root: pass the folder holding the images)"
                if kind == "colmap" else "")
        print(f"rayinit convert: warning: {len(missing)} of {len(scene)} images not found, e.g. "
              f"{missing[0]}; the paths written will not exist{hint}", file=sys.stderr)
    to_json = dst.suffix.lower() == ".json"
    root = None if to_json else Path(image_root) if image_root is not None else default_image_root(scene)
    written = write_scene(scene, dst, overwrite=overwrite, text=text, image_root=root)
    out_kind = "transforms.json" if to_json else f"COLMAP {'text' if text else 'binary'} model"
    where = f"{written}" + ("" if root is None else f" (image names relative to {root})")
    points = "" if scene.points is None else f", {len(scene.points)} points"
    print(f"converted {len(scene)} cameras{points}: {kind} {src} -> {out_kind} {where}")
    return scene
