"""Contact sheet of synthetic scenes: one row per scene (seed), one column per view, mask outline and bbox.

    .venv/bin/python benchmarks/synth_contact_sheet.py [-o docs/images/synthetic_contact_sheet.png]
    .venv/bin/python benchmarks/synth_contact_sheet.py --style capture --scenes 6 --views 4 --cell 224 \
        -o docs/images/capture_contact_sheet.png
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rayinit.data.synthetic import STYLES, synthesize  # noqa: E402

PHOTOS = Path(__file__).resolve().parents[2] / "shared" / "data" / "train_real"


def tile(views, cell: int, outline: bool) -> np.ndarray:
    """One row: the views resized to ``cell`` px, mask contour (green) and bbox (yellow) drawn on top."""
    row = []
    for img, mask, box in zip(views.images, views.masks, views.boxes, strict=True):
        img = np.ascontiguousarray(img)
        if outline:
            contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
            cv2.drawContours(img, contours, -1, (0, 255, 0), 1)
            if np.isfinite(box).all():
                x0, y0, x1, y1 = box.astype(int)
                cv2.rectangle(img, (x0, y0), (x1 - 1, y1 - 1), (255, 255, 0), 1)
        row.append(cv2.resize(img, (cell, cell), interpolation=cv2.INTER_AREA))
    return np.concatenate(row, axis=1)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("-o", "--output", default="docs/images/synthetic_contact_sheet.png")
    p.add_argument("--scenes", type=int, default=8)
    p.add_argument("--views", type=int, default=6)
    p.add_argument("--seed", type=int, default=0, help="first seed (rows are seed, seed + 1, ...)")
    p.add_argument("--seeds", type=int, nargs="+", help="explicit seeds, one row each (overrides --seed)")
    p.add_argument("--cell", type=int, default=128, help="pixels per view on the sheet")
    p.add_argument("--outline", action="store_true", help="draw mask contours and boxes")
    p.add_argument("--style", choices=STYLES, default="floating", help="scene style")
    p.add_argument("--photos", action="store_true",
                   help="use shared/data/train_real photos (the committed sheet is procedural only)")
    args = p.parse_args(argv)
    photo_dir = f"{PHOTOS}/*/images" if args.photos and PHOTOS.is_dir() else None
    rows = []
    for seed in args.seeds or range(args.seed, args.seed + args.scenes):
        views = synthesize(seed, args.views, photo_dir=photo_dir, style=args.style)
        room = f", {views.meta['ground']}, {views.meta['walls']} walls, props {views.meta['props']}" * (
            args.style == "capture")
        print(f"seed {seed}: {views.meta['rig']}, symmetric={views.meta['symmetric']}, "
              f"{views.meta['background']} bg{room}, {'; '.join(views.meta['parts'])}")
        rows.append(tile(views, args.cell, args.outline))
    save_sheet(rows, Path(args.output))


def save_sheet(rows: list[np.ndarray], out: Path) -> None:
    """Stack equally wide uint8 RGB rows into one PNG at ``out``."""
    sheet = Image.fromarray(np.concatenate(rows, axis=0))
    out.parent.mkdir(parents=True, exist_ok=True)
    sheet.save(out, optimize=True)
    print(f"wrote {out} ({out.stat().st_size / 1e6:.2f} MB, {sheet.size[0]}x{sheet.size[1]})")


if __name__ == "__main__":
    main()
