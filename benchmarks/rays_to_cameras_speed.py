"""Time rays -> cameras (plain, robust IRLS, fixed K) for a batch of cameras, float32 and float64.

Usage: .venv/bin/python benchmarks/rays_to_cameras_speed.py [--cameras 8] [--grid 16] [--repeats 50]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time
from collections.abc import Callable
from functools import partial

import torch

from rayinit.geometry import (
    cameras_to_rays,
    rays_to_cameras,
    rays_to_cameras_fixed_K,
    rays_to_cameras_robust,
)


def make_batch(n: int, grid: int, dtype: torch.dtype, device: str, seed: int = 0):
    """Random world-to-camera cameras (OpenCV) with a 224 px square crop; returns rays, K, boxes."""
    gen = torch.Generator().manual_seed(seed)
    q, r = torch.linalg.qr(torch.randn(n, 3, 3, generator=gen, dtype=torch.float64))
    R = q * torch.sign(torch.diagonal(r, dim1=-2, dim2=-1))[:, None, :]
    R = torch.where((torch.linalg.det(R) < 0)[:, None, None], -R, R)
    t = 3 * torch.randn(n, 3, generator=gen, dtype=torch.float64)
    f = 224 * (1 + torch.rand(n, generator=gen, dtype=torch.float64))
    K = torch.zeros(n, 3, 3, dtype=torch.float64)
    K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2], K[:, 2, 2] = f, f, 320, 240, 1
    boxes = torch.tensor([[208.0, 128.0, 432.0, 352.0]], dtype=torch.float64).expand(n, 4)
    R, t, K, boxes = (x.to(dtype=dtype, device=device) for x in (R, t, K, boxes))
    return cameras_to_rays(R, t, K, boxes, grid), K, boxes


def median_ms(fn: Callable[[], object], repeats: int, device: str) -> float:
    """Median wall time of fn in milliseconds, after two warm-up calls."""
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)
    for _ in range(2):
        fn()
    sync()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        sync()
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cameras", type=int, default=8, help="cameras per batch (default 8)")
    parser.add_argument("--grid", type=int, default=16, help="rays per side of the grid (default 16)")
    parser.add_argument("--repeats", type=int, default=50, help="timed repeats per entry (default 50)")
    parser.add_argument("--device", default="cpu", help="torch device (default cpu)")
    parser.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)

    print(f"machine: {platform.machine()} {platform.system()}, os.cpu_count()={os.cpu_count()}, "
          f"torch threads={torch.get_num_threads()}, torch {torch.__version__}, "
          f"python {platform.python_version()}, device {args.device}")
    if args.device.startswith("cuda"):
        print(f"gpu: {torch.cuda.get_device_name(args.device)}")
    print(f"batch: {args.cameras} cameras x {args.grid * args.grid} rays, median of {args.repeats} runs (ms)")
    print(f"{'dtype':<8} {'plain':>9} {'robust':>9} {'fixed_K':>9}")
    for dtype in (torch.float32, torch.float64):
        rays, K, boxes = make_batch(args.cameras, args.grid, dtype, args.device)
        fns = [
            partial(rays_to_cameras, rays, boxes, args.grid),
            partial(rays_to_cameras_robust, rays, boxes, args.grid),
            partial(rays_to_cameras_fixed_K, rays, K, boxes, args.grid),
        ]
        row = [median_ms(fn, args.repeats, args.device) for fn in fns]
        print(f"{str(dtype).removeprefix('torch.'):<8} " + " ".join(f"{v:9.2f}" for v in row))


if __name__ == "__main__":
    main()
