"""Learning curves: validation rot@15 of a training recipe against training scenes seen (log axis).

One recipe = one train config (``configs/train``). The run trains once along its own lr schedule and
stops at log-spaced numbers of training scenes seen (step x batch); at each stop the model is validated
on the held-out synthetic split and on the validation scenes of the real split
(``configs/splits/train_real.json``), N = 3, 5, 8, DDIM 10 steps, beside the no-information answer
(every camera the same) on the very same draws. One JSON line per stop; resumable (``--resume`` is
automatic: a stop already in the file is skipped, training continues from ``checkpoint.pt``).

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/learning_curves.py --config curve_cnn_small \\
        --scenes-seen 64 128 256 512 1024 2048 4096 8192 --out runs/curves
    .venv/bin/python benchmarks/learning_curves.py --plot runs/curves/*.jsonl \\
        --png docs/images/learning_curves.png

``--plot`` draws every file as one curve (synthetic and real panels), fits rot@15 = a + b log10(scenes)
per recipe on its stops (both splits: b is the slope per decade of scenes) and prints the fits and the
scenes (and CPU hours, at the recipe's measured CPU seconds per scene) that the synthetic line predicts
for 50 % and 80 %.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np
import torch

from rayinit import train, validation
from rayinit.metrics import evaluate_cameras

VAL_SYNTH = {"scenes": 10, "seed": 0, "views": 8, "n_views": [3, 5, 8], "draws": 1, "method": "auto",
             "steps": 10}
VAL_REAL = {"split": "train_real", "scenes": 11, "seed": 0, "views": 8, "n_views": [3, 5, 8], "draws": 1,
            "method": "auto", "steps": 10}


def no_information(scenes: list[dict], conf: dict, image_size: int, grid: int) -> float:
    """rot@15 (mean over N) of the answer that gives every image the same rotation, on the draws that
    ``validation.evaluate`` scores."""
    conf = validation.resolve_conf(conf)
    per_n = []
    for n in conf["n_views"]:
        scores = []
        for k, scene in enumerate(scenes):
            for d in range(conf["draws"]):
                s = validation.draw_sample(scene, n, d, conf, image_size, grid, k)
                eye = np.tile(np.eye(3), (n, 1, 1))
                res = evaluate_cameras(eye, np.zeros((n, 3)), s["R"].double(), s["t"].double())
                scores.append(res["rot@15"])
        per_n.append(float(np.mean(scores)))
    return float(np.mean(per_n))


def run(config: str, stops: list[int], out_dir: Path, max_minutes: float | None) -> Path:
    conf = train.load_config(config)
    name = conf["name"]
    out, log_path = out_dir / name, out_dir / f"{name}.jsonl"
    done = {json.loads(line)["scenes_seen"] for line in log_path.read_text().splitlines()} \
        if log_path.is_file() else set()
    per_step = conf["batch_size"]
    conf["steps"] = math.ceil(max(stops) / per_step)  # one lr schedule that ends at the last stop
    conf["val_every"] = 0
    vals = {"synthetic": VAL_SYNTH, "real": VAL_REAL}
    scenes = {key: validation.load_scenes(v) for key, v in vals.items()}
    m = conf["model"]
    chance = {key: no_information(scenes[key], vals[key], m["image_size"], m["grid"]) for key in vals}
    t0 = time.perf_counter()
    for seen in sorted(stops):
        if seen in done:
            continue
        resume = (out / "checkpoint.pt").is_file()
        minutes = None if max_minutes is None else max_minutes - (time.perf_counter() - t0) / 60
        if minutes is not None and minutes <= 0:
            break
        res = train.main(conf, out, resume=resume, max_steps=math.ceil(seen / per_step),
                         max_minutes=minutes, progress=False)
        if res["stopped_early"]:
            break
        model = res["model"].eval()
        row = {"recipe": name, "scenes_seen": seen, "step": res["step"], "loss": res["loss"],
               "cpu_s": res["cpu_s"], "wall_s": res["wall_s"], "threads": torch.get_num_threads()}
        for key, v in vals.items():
            r = validation.evaluate(model, v, scenes=scenes[key])
            row[key] = {"rot@15": r["rot@15_mean"], "cc@0.1": r["cc@0.1_mean"],
                        **{f"rot@15_N{n}": r[f"rot@15_N{n}"] for n in v["n_views"]},
                        "no_information_rot@15": chance[key], "seconds": r["seconds"]}
        with open(log_path, "a") as f:
            f.write(json.dumps(row) + "\n")
        print(f"{name} {seen:>7} scenes (step {res['step']}, {res['cpu_s'] / 60:.1f} CPU min): "
              f"synthetic rot@15 {row['synthetic']['rot@15']:.3f} (chance {chance['synthetic']:.3f}), "
              f"real {row['real']['rot@15']:.3f} (chance {chance['real']:.3f})", flush=True)
    return log_path


def fit(rows: list[dict], key: str = "synthetic") -> tuple[float, float]:
    """Least-squares a, b of rot@15 = a + b log10(scenes seen)."""
    x = np.log10([r["scenes_seen"] for r in rows])
    y = np.array([r[key]["rot@15"] for r in rows])
    b, a = np.polyfit(x, y, 1) if len(rows) > 1 else (0.0, float(y[0]))
    return float(a), float(b)


def extrapolate(a: float, b: float, target: float) -> float:
    """Scenes at which the line a + b log10(scenes) reaches ``target`` (inf: flat or falling, or
    beyond 1e300)."""
    if b <= 1e-3:  # under 0.1 pp per decade: no trend to extrapolate
        return math.inf
    exponent = (target - a) / b
    return 10**exponent if exponent < 300 else math.inf


def plot(files: list[Path], png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), sharey=True)
    for path in files:
        rows = sorted(map(json.loads, path.read_text().splitlines()), key=lambda r: r["scenes_seen"])
        if not rows:
            continue
        name = rows[0]["recipe"]
        cpu_per_scene = rows[-1]["cpu_s"] / rows[-1]["scenes_seen"]
        for ax, key in zip(axes, ("synthetic", "real"), strict=True):
            x = [r["scenes_seen"] for r in rows]
            ax.plot(x, [100 * r[key]["rot@15"] for r in rows], "o-", label=name)
        a, b = fit(rows)
        need = {p: extrapolate(a, b, p) for p in (0.5, 0.8)}
        last = rows[-1]
        a_real, b_real = fit(rows, "real")
        print(f"{name}: real rot@15 = {a_real:.3f} + {b_real:.3f} log10(scenes) (no-information "
              f"{last['real']['no_information_rot@15']:.3f}); last {last['real']['rot@15']:.3f}")
        print(f"{name}: synthetic rot@15 = {a:.3f} + {b:.3f} log10(scenes); "
              f"last {last['synthetic']['rot@15']:.3f} "
              f"at {rows[-1]['scenes_seen']} scenes ({rows[-1]['cpu_s'] / 3600:.2f} CPU h); "
              + "; ".join(f"{int(100 * p)} % needs {s:.3g} scenes = {s * cpu_per_scene / 3600:.3g} CPU h"
                          for p, s in need.items()))
    for ax, key in zip(axes, ("synthetic", "real"), strict=True):
        chance = rows[0][key]["no_information_rot@15"]
        ax.axhline(100 * chance, color="grey", ls="--", label="no-information answer")
        ax.set_xscale("log")
        ax.set_xlabel("training scenes seen")
        ax.set_title({"synthetic": "held-out synthetic split", "real": "real validation split"}[key]
                     + " (N = 3, 5, 8)")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("rot@15 (%)")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=110)
    print(f"wrote {png}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", help="train config (name under configs/train or path)")
    parser.add_argument("--scenes-seen", type=int, nargs="+", default=[64, 128, 256, 512, 1024, 2048, 4096])
    parser.add_argument("--out", type=Path, default=Path("runs/curves"))
    parser.add_argument("--max-minutes", type=float, default=None, help="stop (resumably) after this long")
    parser.add_argument("--plot", type=Path, nargs="+", default=None, metavar="JSONL")
    parser.add_argument("--png", type=Path, default=Path("docs/images/learning_curves.png"))
    args = parser.parse_args()
    if args.plot:
        plot(args.plot, args.png)
    else:
        if not args.config:
            parser.error("--config is needed (or --plot)")
        run(args.config, args.scenes_seen, args.out, args.max_minutes)
