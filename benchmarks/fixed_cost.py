"""The fixed cost of ``rayinit run``: the seconds a run spends outside its stages' own work (process
start-up, imports, the SfM checks' bookkeeping, the outputs and plots).

    .venv/bin/python benchmarks/fixed_cost.py [--scene ../shared/data/fox] [--n 8] [--repeats 3]
        [--json runs/fixed_cost.json]

Each command runs in its own process, ``--repeats`` times; medians are printed:

- ``python -c "import rayinit.cli; rayinit.cli.build_parser(['run'])"``: interpreter start-up and the
  imports of the run command;
- ``rayinit run IMAGES -o OUT --features sift`` on N frames spread over the scene (SfM poses all of
  them, so no learned fallback runs): its wall seconds, split with the report's timings into the stage
  work (SIFT extraction, matching, mapping) and the fixed cost, everything else of the same run: outside
  ``run.main`` (interpreter start-up, imports, argument checks, exit), the checks
  (``sfm.timings["checks"]``), the outputs (``export``: transforms.json, sparse/0, images/, the PLY,
  cameras.png, cameras.html) and the rest of ``run.main`` (image loading, the report). Each split is
  taken within one run and the medians are over the runs, so that the stage work's variation between
  runs does not land in the fixed cost;
- ``python -c "import torch"``: what a run adds where the learned fallback runs (``--mode rays``, or
  auto when SfM leaves images out); a run that SfM completes does not import torch.

Run it on an otherwise idle machine: the seconds are those of this machine's cores at that moment.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def wall(cmd: list[str], env: dict) -> float:
    """Seconds ``cmd`` takes (it must succeed)."""
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - t0


def one_run(images: Path, out: Path, env: dict) -> dict[str, float]:
    """One ``rayinit run`` with the split of the module docstring, all from this one run."""
    seconds = wall([sys.executable, "-m", "rayinit.cli", "run", str(images), "-o", str(out),
                    "--features", "sift", "-q", "--overwrite"], env)
    report = json.loads((out / "report.json").read_text())
    sfm, timings = report["sfm"]["timings"], report["timings"]
    work = sfm.get("features", 0.0) + sfm.get("matching", 0.0) + sfm.get("verification", 0.0) + sfm["mapping"]
    inside = timings["total_before_export"] + timings["export"]
    return {"run": seconds, "stage work": work, "fixed cost": seconds - work,
            "outside run.main": seconds - inside, "checks": sfm.get("checks", 0.0),
            "outputs": timings["export"], "rest of run.main": inside - work - sfm.get("checks", 0.0)
            - timings["export"], "registered": report["sfm"]["registered"]}


def main(scene: Path, n: int, repeats: int) -> dict:
    from rayinit.io import read_scene

    frames = read_scene(scene).images
    pick = sorted({round(k * (len(frames) - 1) / max(n - 1, 1)) for k in range(n)})
    env = {**os.environ, "OMP_NUM_THREADS": "2", "HF_HUB_OFFLINE": "1", "PYTHONPATH": str(REPO)}
    imports = [sys.executable, "-c", "import rayinit.cli; rayinit.cli.build_parser(['run'])"]
    rows: dict[str, list[float]] = {}
    with tempfile.TemporaryDirectory(prefix="rayinit-fixed-") as tmp:
        images = Path(tmp) / "images"
        images.mkdir()
        for i in pick:
            os.symlink(frames[i].absolute(), images / frames[i].name)
        for r in range(repeats):
            rows.setdefault("start-up + imports", []).append(wall(imports, env))
            for key, value in one_run(images, Path(tmp) / "out", env).items():
                rows.setdefault(key, []).append(value)
            rows.setdefault("import torch", []).append(wall([sys.executable, "-c", "import torch"], env))
            print(f"repeat {r + 1}/{repeats}: run {rows['run'][-1]:.2f} s", flush=True)
    med = {k: statistics.median(v) for k, v in rows.items()}
    return {"scene": str(scene), "n": len(pick), "repeats": repeats, "median_s": med, "all_s": rows,
            "machine": platform.processor() or platform.machine(), "cores": os.cpu_count()}


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scene", type=Path, default=REPO.parent / "shared" / "data" / "fox")
    parser.add_argument("--n", type=int, default=8, help="frames spread over the scene (default 8)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json", type=Path, default=Path("runs/fixed_cost.json"))
    args = parser.parse_args()
    result = main(args.scene, args.n, args.repeats)
    for key, value in result["median_s"].items():
        print(f"{key:<20} {value:7.2f}" + (" s" if key != "registered" else ""))
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {args.json}")
