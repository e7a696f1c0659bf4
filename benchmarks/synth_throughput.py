"""Throughput of the synthetic renderer: scene build time vs per-view render time, views/s end to end.

    .venv/bin/python benchmarks/synth_throughput.py [--scenes 30 --views 8 --size 224 --photos --workers 2]
        [--style capture]

Wall-clock numbers depend on what else runs on the machine; the CPU time per view (process time, all
threads) is the steadier figure. ``--workers W`` also times W single-threaded processes (how a data loader
would run it), each rendering its own scenes.
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rayinit.data import STYLES  # noqa: E402
from rayinit.data.synthetic import (  # noqa: E402
    build_capture_scene,
    build_scene,
    mask_boxes,
    sample_rig,
    surface_points,
    synthesize,
)

PHOTOS = Path(__file__).resolve().parents[2] / "shared" / "data" / "train_real"


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenes", type=int, default=30)
    p.add_argument("--views", type=int, default=8, help="views per scene")
    p.add_argument("--size", type=int, default=224)
    p.add_argument("--seed", type=int, default=1000)
    p.add_argument("--photos", action="store_true", help="use shared/data/train_real photos when present")
    p.add_argument("--workers", type=int, default=0, help="also time this many single-threaded processes")
    p.add_argument("--style", choices=STYLES, default="floating",
                   help="scene style (capture: the scene build includes the rig and the room)")
    args = p.parse_args(argv)
    photo_dir = f"{PHOTOS}/*/images" if args.photos and PHOTOS.is_dir() else None
    style = args.style
    synthesize(args.seed, 2, args.size, photo_dir=photo_dir, style=style)  # warm up imports and caches
    build, rig, render, extra, total = [], [], [], [], []
    for k in range(args.scenes):
        seed = args.seed + k
        t0 = time.perf_counter()
        if style == "capture":
            scene, cams, _ = build_capture_scene(seed, args.views, args.size, photo_dir=photo_dir)
            t1 = t2 = time.perf_counter()
        else:
            scene = build_scene(seed, photo_dir)
            t1 = time.perf_counter()
            cams, _ = sample_rig(np.random.default_rng([seed, 1]), scene.hull_points, args.views, args.size)
            t2 = time.perf_counter()
        _, masks, _ = scene.render(cams)
        t3 = time.perf_counter()
        mask_boxes(masks)
        surface_points(scene, np.random.default_rng([seed, 2]), 2048)
        t4 = time.perf_counter()
        build.append(t1 - t0)
        rig.append(t2 - t1)
        render.append((t3 - t2) / args.views)
        extra.append(t4 - t3)
        total.append(t4 - t0)
    t0, c0 = time.perf_counter(), time.process_time()
    for k in range(args.scenes):
        synthesize(args.seed + k, args.views, args.size, photo_dir=photo_dir, style=style)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0

    def ms(x: list[float]) -> str:
        return f"median {1e3 * np.median(x):6.1f} ms, mean {1e3 * np.mean(x):6.1f} ms"

    print(f"{args.scenes} scenes x {args.views} views at {args.size}x{args.size}, "
          f"photos: {photo_dir is not None}, style: {style}")
    print(f"  scene build (mesh, textures, BVH): {ms(build)}")
    print(f"  rig sampling:                      {ms(rig)}")
    print(f"  render per view:                   {ms(render)}  -> {1 / np.mean(render):.0f} views/s "
          "render only")
    print(f"  boxes + surface points per scene:  {ms(extra)}")
    n_views = args.scenes * args.views
    print(f"  synthesize() end to end:           {n_views / wall:.0f} views/s "
          f"({1e3 * wall / args.scenes:.0f} ms per scene, {1e3 * cpu / n_views:.1f} CPU-ms per view)")
    if args.workers:
        os.environ["OMP_NUM_THREADS"] = os.environ["OPENBLAS_NUM_THREADS"] = "1"
        jobs = [(args.seed + 10_000 * (w + 1), args.scenes, args.views, args.size, photo_dir, style)
                for w in range(args.workers)]
        with multiprocessing.get_context("spawn").Pool(args.workers) as pool:
            pool.map(_work, [(s, 1, 2, args.size, photo_dir, style) for s, *_ in jobs])  # warm up
            t0 = time.perf_counter()
            pool.map(_work, jobs)
            wall = time.perf_counter() - t0
        print(f"  {args.workers} single-threaded worker processes: "
              f"{args.workers * args.scenes * args.views / wall:.0f} views/s")


def _work(job: tuple) -> None:
    seed, scenes, views, size, photo_dir, style = job
    for k in range(scenes):
        synthesize(seed + k, views, size, photo_dir=photo_dir, style=style)


if __name__ == "__main__":
    main()
