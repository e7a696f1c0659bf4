"""Scaling with the number of images: ``rayinit run --mode rays``, COLMAP alone and the SfM stage's
``auto`` strategy, seconds and peak memory.

    .venv/bin/python benchmarks/run_scaling.py [--scene ../shared/data/fox] [--n 2 4 8 16 32 43]
        [--no-rays] [--features sift xfeat-lighterglue ...] [--json runs/run_scaling.json]
        [--plot docs/images/run_scaling.png]
    .venv/bin/python benchmarks/run_scaling.py --video 150 --n 100 --features xfeat-lighterglue sift

For every N, N frames spread evenly over the scene's sequence are linked into a folder and these
commands run, each in its own process (so its peak memory is its own: ``os.wait4``'s ``ru_maxrss``):

- ``rayinit run IMAGES -o OUT --mode rays`` (unless ``--no-rays``): the learned prediction (shipped
  diffusion model, DDPM to t = 29; N > 8 by the mini-batch scheme) plus SIFT matching and
  bundle-adjustment refinement, and all outputs (transforms.json, sparse/0, plots); the report's stage
  timings are printed beside the total;
- COLMAP alone: the same image loading, then pycolmap SIFT extraction, exhaustive matching and incremental
  mapping with COLMAP's thresholds (``rayinit.stages.sfm.colmap_alone``; this script re-runs itself with
  ``--child-sfm colmap``);
- SfM auto: the same loading, features and matching, then ``--sfm auto`` (incremental, checks, and the
  further strategies only while images are left out: their mapping seconds are printed);
- with ``--features A B ...``: ``rayinit run IMAGES -o OUT --features A`` (auto mode, all outputs) for
  each, side by side, split into extraction, pair selection, matching, verification, mapping, a
  cascade's later passes and the rest (start-up, imports, the learned fallback where SfM leaves images
  out, refinement, outputs), and the ratio to the first conf's run;
- with ``--video FRAMES``: instead, a synthetic hand-held capture of FRAMES frames (480 px) written as an
  MP4, and ``rayinit run VIDEO --frames N --features A`` for each N and conf.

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


def child_sfm(which: str, images_dir: str, work: str) -> None:
    """COLMAP alone (``which`` = "colmap") or the auto SfM stage ("auto") on ``images_dir`` (this process
    is the one measured); prints registered / N and the stage timings as JSON."""
    from rayinit.stages import images, sfm

    image_set = images.main(images.confs["default"], images_dir, Path(work) / "images")
    conf = sfm.colmap_alone(sfm.confs["default"]) if which == "colmap" else sfm.confs["default"]
    result = sfm.main(conf, image_set, Path(work) / "sfm")
    print(json.dumps({"registered": result.n_registered, "n": len(image_set), "timings": result.timings,
                      "strategy": result.strategy}))


def _child(which: str, images: str, work: Path, env: dict) -> tuple[dict, dict]:
    run = timed([sys.executable, __file__, "--child-sfm", which, images, str(work)], env)
    return run, next((json.loads(x) for x in run["tail"] if x.startswith("{")), {})


def run_features(images: str, out: Path, name: str, env: dict, extra: list[str] | None = None) -> dict:
    """``rayinit run IMAGES --features NAME`` (auto mode), timed, with its stage split from the report."""
    cmd = [sys.executable, "-m", "rayinit.cli", "run", images, "-o", str(out), "--features", name, "-q",
           *(extra or [])]
    res = timed(cmd, env)
    report = json.loads((out / "report.json").read_text()) if res["rc"] == 0 else {}
    sfm = report.get("sfm", {}).get("timings", {})
    split = {"extraction": sfm.get("features", 0.0), "pair selection": sfm.get("pair_selection", 0.0),
             "matching": sfm.get("matching", 0.0), "verification": sfm.get("verification", 0.0),
             "mapping": sfm.get("mapping", 0.0),
             "cascade": sum(p["seconds"] for p in report.get("sfm", {}).get("cascade", []))}
    split["rest"] = res["seconds"] - sum(split.values())
    return {**res, "split": split, "sfm_registered": report.get("sfm", {}).get("registered")}


def main(scene: Path, ns: list[int], threads: int, rays: bool = True, features: list[str] | None = None
         ) -> list[dict]:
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
            row = {"n": len(pick)}
            if rays:
                out = tmp / "out"
                row["rays"] = timed([sys.executable, "-m", "rayinit.cli", "run", images, "-o", str(out),
                                     "--mode", "rays", "-q"], env)
                report = json.loads((out / "report.json").read_text()) if row["rays"]["rc"] == 0 else {}
                row["rays_stages"] = report.get("timings", {})
            row["colmap"], reg = _child("colmap", images, tmp / "w", env)
            row["auto"], auto = _child("auto", images, tmp / "a", env)
            row["features"] = {name: run_features(images, tmp / f"run_{name}", name, env)
                               for name in features or []}
        row |= {"colmap_registered": reg.get("registered"), "auto_registered": auto.get("registered"),
                "auto_strategy": auto.get("strategy"), "auto_timings": auto.get("timings", {})}
        rows.append(row)
        line = f"N={row['n']:>3}: "
        if rays:
            stages = ", ".join(f"{k} {v:.1f}" for k, v in row["rays_stages"].items()
                               if k in ("images", "features", "predict", "two_view", "refine"))
            line += f"rays {row['rays']['seconds']:7.1f} s {row['rays']['peak_mb']:7.0f} MB ({stages}) | "
        mapping = ", ".join(f"{k[8:]} {v:.1f}" for k, v in row["auto_timings"].items()
                            if k.startswith("mapping_"))
        colmap, auto = row["colmap"], row["auto"]
        print(line + f"colmap {colmap['seconds']:6.1f} s {colmap['peak_mb']:5.0f} MB, registered "
              f"{row['colmap_registered']}/{row['n']} | sfm auto {auto['seconds']:6.1f} s "
              f"({auto['seconds'] / colmap['seconds']:.2f}x), posed {row['auto_registered']}/"
              f"{row['n']} by {row['auto_strategy']} (mapping s: {mapping})", flush=True)
        for name, res in row["features"].items():
            split = ", ".join(f"{k} {v:.1f}" for k, v in res["split"].items())
            print(f"  rayinit run --features {name}: {res['seconds']:.1f} s, SfM posed "
                  f"{res['sfm_registered']}/{row['n']} ({split})", flush=True)
        runs = [(k, row[k]) for k in ("rays", "colmap", "auto") if k in row] + list(row["features"].items())
        for name, res in runs:
            if res["rc"] != 0:
                print(f"  {name} failed (exit {res['rc']}): {' | '.join(res['tail'])}")
    return rows


def synthetic_video(path: Path, frames: int, size: int = 480, seed: int = 5) -> Path:
    """A hand-held capture of the synthetic scene of ``seed`` (``rayinit.data.synthetic``, a partial arc in
    order) as an MP4 of ``frames`` frames of ``size`` px, 10 frames per second."""
    import cv2

    from rayinit.data.synthetic import synthesize

    views = synthesize(seed, frames, size=size, style="capture", rig="handheld")
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 10.0, (size, size))
    for rgb in views.images:
        writer.write(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    writer.release()
    return path


def video_main(ns: list[int], threads: int, features: list[str], frames: int) -> list[dict]:
    """``rayinit run VIDEO --frames N --features F`` on a synthetic hand-held video of ``frames`` frames,
    for each N and F: seconds, peak MB, the stage split and the images SfM posed."""
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "HF_HUB_OFFLINE": "1"}
    rows = []
    with tempfile.TemporaryDirectory(prefix="rayinit-video-") as tmp:
        tmp = Path(tmp)
        clip = synthetic_video(tmp / "capture.mp4", frames)
        for n in ns:
            row = {"n": n, "features": {}}
            for name in features:
                res = run_features(str(clip), tmp / f"run_{n}_{name}", name, env, ["--frames", str(n)])
                row["features"][name] = res
                split = ", ".join(f"{k} {v:.1f}" for k, v in res["split"].items())
                print(f"video, {n} frames, --features {name}: {res['seconds']:.1f} s, "
                      f"{res['peak_mb']:.0f} MB peak, SfM posed {res['sfm_registered']}/{n} ({split})",
                      flush=True)
            rows.append(row)
    return rows


def features_table(rows: list[dict]) -> str:
    """``rayinit run`` by features conf: seconds, ratio to the first conf, the split, SfM-posed images."""
    lines = ["| N | features | run s | x first | extraction s | pair selection s | matching s | "
             "verification s | mapping s | cascade s | rest s | SfM posed |",
             "|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        first = next(iter(r["features"].values()), None)
        for name, res in r["features"].items():
            s = res["split"]
            cells = [r["n"], name, f"{res['seconds']:.1f}", f"{res['seconds'] / first['seconds']:.2f}",
                     *(f"{s[k]:.1f}" for k in ("extraction", "pair selection", "matching", "verification",
                                               "mapping", "cascade", "rest")),
                     f"{res['sfm_registered']}/{r['n']}"]
            lines.append("| " + " | ".join(map(str, cells)) + " |")
    return "\n".join(lines)


def table(rows: list[dict]) -> str:
    rays = "rays" in rows[0]
    head = ("| N | rays: s | rays: peak MB | predict s | features s | two-view s | refine s " if rays
            else "| N ")
    lines = [head + "| COLMAP: s | COLMAP: peak MB | COLMAP registered | SfM auto: s | auto / COLMAP "
             "| auto posed | auto strategy | extra mapping s |",
             "|---:|" + "---:|" * (6 if rays else 0) + "---:|---:|---:|---:|---:|---:|---|---:|"]
    for r in rows:
        line = f"| {r['n']} "
        if rays:
            st = r["rays_stages"]
            line += (f"| {r['rays']['seconds']:.1f} | {r['rays']['peak_mb']:.0f} | "
                     f"{st.get('predict', float('nan')):.1f} | {st.get('features', float('nan')):.1f} | "
                     f"{st.get('two_view', float('nan')):.1f} | {st.get('refine', float('nan')):.1f} ")
        extra = sum(v for k, v in r["auto_timings"].items()
                    if k.startswith("mapping_") and k != "mapping_incremental")
        colmap, auto = r["colmap"]["seconds"], r["auto"]["seconds"]
        lines.append(line + f"| {colmap:.1f} | {r['colmap']['peak_mb']:.0f} | "
                     f"{r['colmap_registered']}/{r['n']} | {auto:.1f} | {auto / colmap:.2f} | "
                     f"{r['auto_registered']}/{r['n']} | {r['auto_strategy']} | {extra:.1f} |")
    return "\n".join(lines)


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ns = [r["n"] for r in rows]
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for key, label in (("rays", "rayinit run --mode rays"), ("colmap", "COLMAP alone (pycolmap)"),
                       ("auto", "SfM stage, --sfm auto")):
        if key in rows[0]:
            axes[0].plot(ns, [r[key]["seconds"] for r in rows], "o-", label=label)
            axes[1].plot(ns, [r[key]["peak_mb"] for r in rows], "o-", label=label)
    if "rays" in rows[0]:
        axes[0].plot(ns, [r["rays_stages"].get("predict", float("nan")) for r in rows], "o--",
                     label="  of which: prediction")
    for name in rows[0].get("features", {}):
        for ax, key in zip(axes, ("seconds", "peak_mb"), strict=True):
            ax.plot(ns, [r["features"][name][key] for r in rows], "s-",
                    label=f"rayinit run --features {name}")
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
    if len(sys.argv) == 5 and sys.argv[1] == "--child-sfm":
        child_sfm(sys.argv[2], sys.argv[3], sys.argv[4])
        sys.exit(0)
    fmt = argparse.RawDescriptionHelpFormatter
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=fmt)
    parser.add_argument("--scene", type=Path, default=REPO.parent / "shared" / "data" / "fox")
    parser.add_argument("--n", type=int, nargs="+", default=[2, 4, 8, 16, 32, 43])
    parser.add_argument("--threads", type=int, default=1, help="torch threads of the children (default 1)")
    parser.add_argument("--no-rays", action="store_true", help="only COLMAP alone and the SfM auto stage")
    parser.add_argument("--features", nargs="+", default=None, metavar="NAME",
                        help="also rayinit run (auto) with each of these features confs, side by side")
    parser.add_argument("--video", type=int, default=None, metavar="FRAMES",
                        help="instead: rayinit run on a synthetic hand-held video of FRAMES frames with "
                        "--frames N for each --n, for each --features conf")
    parser.add_argument("--json", type=Path, default=REPO / "runs" / "run_scaling.json")
    parser.add_argument("--plot", type=Path, default=REPO / "runs" / "run_scaling.png")
    args = parser.parse_args()
    import platform

    if args.video:
        rows = video_main(args.n, args.threads, args.features or ["xfeat-lighterglue"], args.video)
        print(features_table(rows))
        sys.exit(0)
    result = main(args.scene, args.n, args.threads, rays=not args.no_rays, features=args.features)
    print(table(result))
    if args.features:
        print(features_table(result))
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps({"scene": str(args.scene), "threads": args.threads,
                                     "machine": platform.processor() or platform.machine(),
                                     "cores": os.cpu_count(), "rows": result}, indent=1) + "\n")
    plot(result, args.plot)
    print(f"wrote {args.json} and {args.plot}")
