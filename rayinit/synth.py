"""``rayinit synth -o DIR``: write procedural multi-view training scenes with exact cameras."""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from rayinit.data import STYLES
from rayinit.data.synthetic import RIGS, SyntheticViews, synthesize
from rayinit.data.textures import list_photos
from rayinit.data.user_mesh import load_mesh
from rayinit.io.atomic import atomic_output
from rayinit.io.nerfstudio import write_transforms
from rayinit.scene import Scene

DESCRIPTION = """\
Render K random scenes of N views each: a random object (deformed, composed primitives), procedural or
photo textures, a background, one light, and an object-centric camera rig; with --style capture the
object rests upright on a table or floor in a room, with props, mostly seen from a hand-held arc.
Scene k uses seed S + k and is written to DIR/scene_<S + k, 6 digits>; the same seed gives
byte-identical files.

--mesh FILE renders your own object instead, with exact cameras: any mesh trimesh reads (.obj, .ply,
.glb / .gltf, .stl, .off, ...), normalised to the random objects' scale, X = scale * (X_file - centre)
(centre: its bounding-box centre; scale: 1 / the distance of its farthest vertex from it), in the file's
axes; with --style capture it is also turned to rest upright, X_world = R X + T. Cameras and
sparse_pc.ply are in those units; "rayinit_synthetic" -> "mesh" records centre and scale (and
"object_to_world" R, T). It is coloured by its image texture, else its vertex / face colours, else its
material colour, else plain grey; each seed draws background, light and cameras.

Layout of each scene folder:
  images/000.png ...    RGB renders (SIZE x SIZE)
  masks/000.png ...     object masks, 0 / 255
  bboxes.json           [[x0, y0, x1, y1], ...] tight mask boxes in sorted file-name order, pixel-edge
                        coordinates (mask columns 3..7 -> x0 = 3, x1 = 8); null for an empty mask
  transforms.json       nerfstudio cameras (camera-to-world, OpenGL axes), per-frame intrinsics, exact;
                        "rayinit_synthetic" holds the scene description (rig, object, symmetric, ...)
  sparse_pc.ply         surface points of the object with their albedo

DIR is written atomically and is not replaced unless --overwrite.
"""


def register(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the ``synth`` sub-command."""
    parser = subparsers.add_parser(
        "synth", help="render procedural multi-view training scenes with exact cameras",
        description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("-o", "--output", required=True, metavar="DIR", help="output folder")
    parser.add_argument("--scenes", type=int, default=1, metavar="K", help="number of scenes (default 1)")
    parser.add_argument("--views", type=int, default=8, metavar="N", help="views per scene (default 8)")
    parser.add_argument("--seed", type=int, default=0, metavar="S",
                        help="seed of the first scene (default 0)")
    parser.add_argument("--size", type=int, default=224, help="image side in pixels (default 224)")
    parser.add_argument("--rig", choices=RIGS, default=None, help="camera rig (default: random per scene)")
    parser.add_argument("--style", choices=STYLES, default="floating",
                        help="scene style: the object alone in front of a distant background (floating, "
                        "default) or on a table / floor in a room (capture)")
    parser.add_argument("--photo-dir", metavar="DIR|GLOB", default=None,
                        help="optional photos for textures and backgrounds (folder or glob, e.g. "
                        "'shared/data/train_real/*/images')")
    parser.add_argument("--mesh", metavar="FILE", default=None,
                        help="render this mesh file (any format trimesh reads) instead of random objects; "
                        "see above for its normalisation")
    parser.add_argument("--overwrite", action="store_true", help="replace DIR if it exists")
    parser.set_defaults(func=run)
    return parser


def run(args: argparse.Namespace) -> int:
    main(args.output, args.scenes, args.views, args.seed, size=args.size, overwrite=args.overwrite,
         rig=args.rig, photo_dir=args.photo_dir, style=args.style, mesh=args.mesh)
    return 0


def main(out_dir: str | os.PathLike, scenes: int, views: int, seed: int, size: int = 224,
         overwrite: bool = False, rig: str | None = None, photo_dir=None,
         style: str = "floating", mesh: str | os.PathLike | None = None) -> list[Path]:
    """Write ``scenes`` scenes of ``views`` views (seeds ``seed`` ...) under ``out_dir``, atomically; of the
    object in the file ``mesh`` where given (``rayinit.data.user_mesh``), else of random objects.

    Raises FileExistsError if ``out_dir`` exists (and is not empty) and not ``overwrite``, FileNotFoundError
    / ValueError for a missing or unusable ``mesh``; returns the scene folders.
    """
    if scenes < 1 or views < 1 or seed < 0 or size < 8:
        raise ValueError(f"need --scenes >= 1, --views >= 1, --seed >= 0 and --size >= 8, got {scenes}, "
                         f"{views}, {seed}, {size}")
    if photo_dir is not None and not isinstance(photo_dir, list | tuple) and not list_photos(str(photo_dir)):
        raise FileNotFoundError(f"--photo-dir {photo_dir}: no photos there (a missing folder, or a folder or "
                                "glob without .jpg / .png files)")
    user = load_mesh(mesh) if mesh is not None else None
    given = (user.mesh, [user.material]) if user is not None else None
    out_dir = Path(out_dir)
    names = [scene_name(seed + k) for k in range(scenes)]
    with atomic_output(out_dir, overwrite=overwrite) as tmp:
        tmp.mkdir(parents=True)
        bar = tqdm(names, desc="synth", unit="scene", file=sys.stderr, disable=scenes < 2)
        for k, name in enumerate(bar):
            views_k = synthesize(seed + k, views, size, rig=rig, photo_dir=photo_dir, style=style,
                                 given=given)
            if user is not None:
                views_k.meta["mesh"] = user.meta
            write_scene(views_k, tmp / name)
    print(f"wrote {scenes} scene{'s' * (scenes > 1)} x {views} views ({size} px) to {out_dir}")
    return [out_dir / name for name in names]


def scene_name(seed: int) -> str:
    """The folder name of the scene of ``seed``: scene_000123."""
    return f"scene_{seed:06d}"


def write_scene(views: SyntheticViews, folder: Path) -> Path:
    """Write one scene (world-to-camera OpenCV cameras, stored as nerfstudio camera-to-world OpenGL) into
    ``folder``: images, masks, bboxes.json, transforms.json, sparse_pc.ply."""
    (folder / "images").mkdir(parents=True)
    (folder / "masks").mkdir()
    digits = max(3, len(str(len(views.images) - 1)))
    images, masks = [], []
    for i, (image, mask) in enumerate(zip(views.images, views.masks, strict=True)):
        images.append(folder / "images" / f"{i:0{digits}d}.png")
        masks.append(folder / "masks" / f"{i:0{digits}d}.png")
        if not cv2.imwrite(str(images[-1]), cv2.cvtColor(image, cv2.COLOR_RGB2BGR)):
            raise OSError(f"cannot write {images[-1]}")
        if not cv2.imwrite(str(masks[-1]), mask.astype(np.uint8) * 255):
            raise OSError(f"cannot write {masks[-1]}")
    boxes = [[int(v) if math.isfinite(v) else None for v in box] for box in views.boxes.tolist()]
    (folder / "bboxes.json").write_text(json.dumps(boxes) + "\n", encoding="utf-8")
    scene = Scene(views.cameras, images, masks, views.points, views.point_colors)
    write_transforms(scene, folder / "transforms.json", extra={"rayinit_synthetic": views.meta})
    return folder
