"""How much two ``rayinit run`` calls on the same photos and options differ: byte-identical outputs or not,
the world frame (rotation between the two outputs' first cameras, centres after the best similarity), and
the relative rotations between the images (the pose information itself).

    OMP_NUM_THREADS=2 .venv/bin/python benchmarks/repeatability.py PHOTOS_DIR [--runs 3] [--threads 2]

Runs ``rayinit run PHOTOS_DIR`` ``--runs`` times with ``--threads`` (default: the default, 2) into a
temporary folder and compares every run with the first on the images both wrote (world-to-camera
OpenCV poses of their COLMAP models).
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
import pycolmap

from rayinit import run
from rayinit.metrics import rotation_angle_deg, umeyama


def poses(out: Path) -> dict[str, np.ndarray]:
    """Image name -> 3 x 4 world-to-camera OpenCV matrix of ``out/sparse/0``."""
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    return {im.name: im.cam_from_world().matrix() for im in rec.images.values() if im.has_pose}


def compare(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> dict:
    names = sorted(set(a) & set(b))
    Ra, Rb = np.array([a[n][:, :3] for n in names]), np.array([b[n][:, :3] for n in names])
    ca = np.array([-a[n][:, :3].T @ a[n][:, 3] for n in names])
    cb = np.array([-b[n][:, :3].T @ b[n][:, 3] for n in names])
    rel = [rotation_angle_deg((Ra[i] @ Ra[j].T) @ (Rb[i] @ Rb[j].T).T)
           for i in range(len(names)) for j in range(i + 1, len(names))]
    out = {"images": len(names), "max_relative_rotation_deg": float(max(rel, default=0.0)),
           "world_rotation_deg": float(rotation_angle_deg(Ra[0] @ Rb[0].T)) if names else None}
    if len(names) >= 3:
        s, R, t = umeyama(cb, ca)
        spread = np.linalg.norm(ca - ca.mean(0), axis=1).mean()
        moved = np.linalg.norm(s * cb @ R.T + t - ca, axis=1).max()
        out["max_centre_after_similarity"] = float(moved / spread)  # in units of the camera spread
    return out


def main(photos: Path, runs: int, threads: int | None) -> None:
    with tempfile.TemporaryDirectory(prefix="rayinit-repeat-") as tmp:
        outs = []
        for k in range(runs):
            out = Path(tmp) / f"out{k}"
            run.main(photos, out, threads=threads)
            outs.append(out)
        first = {p.relative_to(outs[0]): p.read_bytes() for p in outs[0].rglob("*.bin")}
        for out in outs[1:]:
            same = first == {p.relative_to(out): p.read_bytes() for p in out.rglob("*.bin")}
            print(f"{out.name}: COLMAP model byte-identical {same}; {compare(poses(outs[0]), poses(out))}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("photos", type=Path)
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--threads", type=int, default=None)
    args = parser.parse_args()
    main(args.photos, args.runs, args.threads)
