"""Scaling with the number of images: ``rayinit run --mode rays`` and COLMAP alone, seconds and peak memory.

    .venv/bin/python benchmarks/run_scaling.py [--scene ../shared/data/fox] [--n 2 4 8 16 32 43]
        [--json runs/run_scaling.json] [--plot docs/images/run_scaling.png]

For every N, N frames spread evenly over the scene's sequence are linked into a folder and two commands
run, each in its own process (so its peak memory is its own: ``os.wait4``'s ``ru_maxrss`` of that child):

- ``rayinit run IMAGES -o OUT --mode rays``: the learned prediction (shipped diffusion model, DDPM to
  t = 29; N > 8 by the mini-batch scheme) plus SIFT matching and bundle-adjustment refinement, and all
  outputs (transforms.json, sparse/0, plots); the report's stage timings are printed beside the total;
- COLMAP alone: the same image loading, then pycolmap SIFT extraction, exhaustive matching and incremental
  mapping (``rayinit.sfm``; this script re-runs itself with ``--child-colmap``).

Wall-clock seconds include process start and imports (about 2-3 s). The accuracy of the poses is not
measured here (see ``rayinit benchmark``).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def timed(cmd: list[str], env: dict) -> dict:
    """Run ``cmd``; wall seconds, peak RSS (MB) of that process alone, exit status, last output lines."""
    t0 = time.perf_counter()
    with tempfile.TemporaryFile("w+") as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env, text=True)
        _, status, usage = os.wait4(proc.pid, 0)
        proc.returncode = os.waitstatus_to_exitcode(status)
        log.seek(0)
        tail = log.read().strip().splitlines()[-3:]
    return {"seconds": round(time.perf_counter() - t0, 2), "peak_mb": round(usage.ru_maxrss / 1024, 1),
            "rc": proc.returncode, "tail": tail}


def child_colmap(images_dir: str, work: str) -> None:
    """COLMAP alone on ``images_dir`` (this process is the one measured); prints registered / N as JSON."""
    from rayinit import images, sfm

    image_set = images.main(images.confs["default"], images_dir, Path(work) / "images")
    result = sfm.main({**sfm.confs["default"], "min_observations": 0}, image_set, Path(work) / "sfm")
    print(json.dumps({"registered": result.n_registered, "n": len(image_set), "timings": result.timings}))


def main(scene: Path, ns: list[int], threads: int) -> list[dict]:
    import numpy as np

    from rayinit.io import read_scene

    frames = read_scene(scene).images
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "HF_HUB_OFFLINE": "1"}
    rows = []
    for n in ns:
        if n > len(frames):
            raise ValueError(f"{scene} has {len(frames)} frames, fewer than N = {n}")
        pick = sorted({int(round(x)) for x in np.linspace(0, len(frames) - 1, n)})
        with tempfile.TemporaryDirectory(prefix="rayinit-scaling-") as tmp:
            tmp = Path(tmp)
            (tmp / "images").mkdir()
            for i in pick:
                os.symlink(frames[i].absolute(), tmp / "images" / frames[i].name)
            images = str(tmp / "images")
            rays = timed([sys.executable, "-m", "rayinit.cli", "run", images, "-o", str(tmp / "out"),
                          "--mode", "rays", "-q"], env)
            report = json.loads((tmp / "out" / "report.json").read_text()) if rays["rc"] == 0 else {}
            colmap = timed([sys.executable, __file__, "--child-colmap", images, str(tmp / "w")], env)
            reg = next((json.loads(x) for x in colmap["tail"] if x.startswith("{")), {})
        row = {"n": len(pick), "rays": rays, "rays_stages": report.get("timings", {}), "colmap": colmap,
               "colmap_registered": reg.get("registered")}
        rows.append(row)
        stages = ", ".join(f"{k} {v:.1f}" for k, v in row["rays_stages"].items()
                           if k in ("images", "features", "predict", "refine"))
        print(f"N={row['n']:>3}: rays {rays['seconds']:7.1f} s {rays['peak_mb']:7.0f} MB ({stages}) | "
              f"colmap {colmap['seconds']:7.1f} s {colmap['peak_mb']:7.0f} MB, registered "
              f"{row['colmap_registered']}/{row['n']}", flush=True)
        for name in ("rays", "colmap"):
            if row[name]["rc"] != 0:
                print(f"  {name} failed (exit {row[name]['rc']}): {' | '.join(row[name]['tail'])}")
    return rows


def table(rows: list[dict]) -> str:
    lines = ["| N | rays: s | rays: peak MB | predict s | features s | refine s | COLMAP: s "
             "| COLMAP: peak MB | COLMAP registered |", "|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        st = r["rays_stages"]
        lines.append(f"| {r['n']} | {r['rays']['seconds']:.1f} | {r['rays']['peak_mb']:.0f} | "
                     f"{st.get('predict', float('nan')):.1f} | {st.get('features', float('nan')):.1f} | "
                     f"{st.get('refine', float('nan')):.1f} | {r['colmap']['seconds']:.1f} | "
                     f"{r['colmap']['peak_mb']:.0f} | {r['colmap_registered']}/{r['n']} |")
    return "\n".join(lines)


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ns = [r["n"] for r in rows]
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for key, label in (("rays", "rayinit run --mode rays"), ("colmap", "COLMAP alone (pycolmap)")):
        axes[0].plot(ns, [r[key]["seconds"] for r in rows], "o-", label=label)
        axes[1].plot(ns, [r[key]["peak_mb"] for r in rows], "o-", label=label)
    axes[0].plot(ns, [r["rays_stages"].get("predict", float("nan")) for r in rows], "o--",
                 label="  of which: prediction")
    axes[0].set(xlabel="N images", ylabel="seconds", title="wall-clock time")
    axes[1].set(xlabel="N images", ylabel="MB", title="peak resident memory")
    for ax in axes:
        ax.set_xticks(ns)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    if len(sys.argv) == 4 and sys.argv[1] == "--child-colmap":
        child_colmap(sys.argv[2], sys.argv[3])
        sys.exit(0)
    fmt = argparse.RawDescriptionHelpFormatter
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=fmt)
    parser.add_argument("--scene", type=Path, default=REPO.parent / "shared" / "data" / "fox")
    parser.add_argument("--n", type=int, nargs="+", default=[2, 4, 8, 16, 32, 43])
    parser.add_argument("--threads", type=int, default=1, help="torch threads of the children (default 1)")
    parser.add_argument("--json", type=Path, default=REPO / "runs" / "run_scaling.json")
    parser.add_argument("--plot", type=Path, default=REPO / "runs" / "run_scaling.png")
    args = parser.parse_args()
    import platform

    result = main(args.scene, args.n, args.threads)
    print(table(result))
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps({"scene": str(args.scene), "threads": args.threads,
                                     "machine": platform.processor() or platform.machine(),
                                     "cores": os.cpu_count(), "rows": result}, indent=1) + "\n")
    plot(result, args.plot)
    print(f"wrote {args.json} and {args.plot}")
