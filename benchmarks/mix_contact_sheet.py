"""Contact sheet of the mixed training stream: what the model sees, one row per training sample.

    .venv/bin/python benchmarks/mix_contact_sheet.py [--config mixed_cpu] [--steps 0 1 2 3]
        [-o docs/images/mix_contact_sheet.png]

Each row is one sample of the given training steps (``rayinit.train.StepBatches``, so exactly the
batches training uses): its N crops as the network gets them (after crop jitter and, for real photos,
colour jitter / blur / noise), labelled with the scene name (real: a train scene of the split;
synthetic: ``synth``) and the largest angle between two of its optical axes (wide-baseline draws show
large angles).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from synth_contact_sheet import save_sheet  # noqa: E402  (this folder is on sys.path when run as a script)

from rayinit import train  # noqa: E402


def spread_deg(R: np.ndarray) -> float:
    """Largest angle between two optical axes (camera z in world) of world-to-camera rotations (N, 3, 3)."""
    z = R[:, 2, :]
    return float(np.degrees(np.arccos(np.clip(z @ z.T, -1.0, 1.0))).max())


def row(images: np.ndarray, label: str, cell: int, width: int) -> np.ndarray:
    """Crops (N, 3, S, S) in [-1, 1] -> one labelled strip ``width`` cells wide."""
    strip = np.full((cell, cell * width, 3), 255, np.uint8)
    for k, img in enumerate(images[:width]):
        rgb = ((img.transpose(1, 2, 0) + 1) * 127.5).clip(0, 255).astype(np.uint8)
        strip[:, k * cell:(k + 1) * cell] = cv2.resize(rgb, (cell, cell), interpolation=cv2.INTER_AREA)
    cv2.rectangle(strip, (0, 0), (len(label) * 7 + 6, 16), (0, 0, 0), -1)
    cv2.putText(strip, label, (3, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
    return strip


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default="mixed_cpu", help="train config (name in configs/train or path)")
    p.add_argument("--steps", type=int, nargs="+", default=[0, 1, 2, 3], help="training steps to show")
    p.add_argument("--cell", type=int, default=112, help="pixels per crop on the sheet")
    p.add_argument("-o", "--output", default="docs/images/mix_contact_sheet.png")
    args = p.parse_args(argv)
    conf = train.load_config(args.config)
    batches = train.StepBatches(conf)
    width = batches.n_views[1]
    real = {p.name for p in batches.real.folders} if batches.real is not None else set()
    rows = []
    for step in args.steps:
        batch = batches[step]
        for j in range(batch["images"].shape[0]):
            valid = batch["valid"][j].numpy()
            scene = batch["scene"][j] if batch["scene"][j] in real else "synthetic"
            spread = spread_deg(batch["R"][j][valid].numpy())
            label = f"step {step}: {scene}, N={int(valid.sum())}, axes spread {spread:.0f} deg"
            print(label)
            rows.append(row(batch["images"][j][valid].numpy(), label, args.cell, width))
    save_sheet(rows, Path(args.output))


if __name__ == "__main__":
    main()
