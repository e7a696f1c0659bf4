"""Inference cost vs number of images N: seconds and peak memory per sampler, for a ray model.

    .venv/bin/python benchmarks/inference_cost.py [--model default] [--paper] [--n 2 4 8 16 32]

Each (model, N) runs in a fresh Python process so that its peak memory is its own: the reported memory is
the growth of the process's peak resident set size (``resource.getrusage(RUSAGE_SELF).ru_maxrss``) over
the inference calls (warm-up included), measured after the model is loaded and the inputs prepared
(weights not included: "model MB" is the growth from before building the model to that point; all
samplers of one N share the process, so it is the peak over them; N > 8 runs the reference's
mini-batches of 8 images sharing image 0). Times are wall-clock seconds from the prepared crops to
cameras (backbone features + sampling + ``rays_to_prediction``), after a warm-up call
(a regression call at the same N); runs under 5 s are repeated and the best of 3 kept:

- regression: one network call at t = T-1;
- ddim10: DDIM with 10 steps from T-1 to t = 29 ("few-step");
- ddpm_t30: deterministic DDPM stopped at t = 29 (71 network calls; the method's default);
- ddpm_full: all 100 steps (to t = 0).

A sampler whose estimated time (network calls x the regression call's time) exceeds ``--budget`` seconds
is skipped and its estimate printed in brackets. ``--paper`` adds the paper-size config
(``configs/model/paper.json``: DINOv2 ViT-S/14 + DiT 1152 x 16, 16 x 16 rays) with random weights.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

SAMPLERS = {"regression": ("regression", None, None, 1), "ddim10": ("diffusion", 10, 29, 10),
            "ddpm_t30": ("diffusion", None, 29, 71), "ddpm_full": ("diffusion", None, 0, 100)}


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: KiB


def measure(model_spec: str, n: int, budget: float, threads: int, repeat_below: float = 5.0) -> dict:
    """In this process: load the model, prepare n random images, time every sampler."""
    import numpy as np
    import torch

    torch.set_num_threads(threads)
    from rayinit.models import RayModel, count_parameters, load_model, prepare_inputs, rays_to_prediction

    rss0 = _rss_mb()
    if model_spec.startswith("config:"):
        torch.manual_seed(0)
        model = RayModel(model_spec.removeprefix("config:")).eval()
        source = "random weights"
    else:
        model = load_model(model_spec)
        source = "trained weights"
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 256, (240, 320, 3), dtype=np.uint8) for _ in range(n)]
    boxes = [[40.0 + i, 20.0, 280.0 - i, 220.0] for i in range(n)]
    inputs = prepare_inputs(images, boxes, model.config["image_size"], model.grid)
    crops, ndc = inputs["images"], inputs["ndc"].float()

    def run(method: str, steps: int | None, stop_t: int | None) -> float:
        gen = torch.Generator().manual_seed(0)
        t0 = time.perf_counter()
        with torch.no_grad():
            if model.mode == "rt":
                model.predict_rt(ndc, inputs["crop_boxes"], images=crops, generator=gen)
            else:
                rays = model.sample(ndc, images=crops, method=method, steps=steps, stop_t=stop_t,
                                    generator=gen)
                rays = model.to_internal_rays(rays[0].float())
                try:
                    rays_to_prediction(rays, inputs["crop_boxes"], model.grid,
                                       image_sizes=inputs["image_sizes"])
                except ValueError:
                    pass  # random weights may give rays that admit no camera: the time still counts
        return time.perf_counter() - t0

    base = _rss_mb()
    run("regression", None, None)  # warm-up
    out = {"model": model_spec, "n": n, "params_M": count_parameters(model)["total"] / 1e6, "source": source,
           "mode": model.mode, "times": {}, "estimates": {}}
    per_call = None
    for name, (method, steps, stop_t, calls) in SAMPLERS.items():
        if model.mode != "diffusion" and method == "diffusion":
            continue
        if per_call is not None and per_call * calls > budget:
            out["estimates"][name] = per_call * calls
            continue
        seconds = run(method, steps, stop_t)
        if seconds < repeat_below:  # short runs: best of 3 (the machine may be shared)
            seconds = min(seconds, run(method, steps, stop_t), run(method, steps, stop_t))
        out["times"][name] = seconds
        if name == "regression":
            per_call = seconds
    out["peak_rss_delta_mb"] = _rss_mb() - base
    out["model_rss_mb"] = base - rss0
    return out


def _subprocess(model_spec: str, n: int, budget: float, threads: int) -> dict:
    cmd = [sys.executable, __file__, "--child", model_spec, str(n), str(budget), str(threads)]
    env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=REPO)
    if proc.returncode != 0:
        raise RuntimeError(f"{model_spec} N={n} failed:\n{proc.stderr[-2000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    return f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, load average {load:.2f}"


def table(rows: list[dict]) -> str:
    names = list(SAMPLERS)
    head = "| model | N | " + " | ".join(f"{n} s" for n in names) + " | inference peak RSS MB | model MB |"
    lines = [head, "|" + "---|" * (len(names) + 4)]
    for r in rows:
        cells = []
        for name in names:
            if name in r["times"]:
                cells.append(f"{r['times'][name]:.2f}")
            elif name in r["estimates"]:
                cells.append(f"[~{r['estimates'][name]:.0f}, skipped]")
            else:
                cells.append("-")
        label = f"{r['label']} ({r['params_M']:.1f} M, {r['source']})"
        mem = f" | {r['peak_rss_delta_mb']:.0f} | {r['model_rss_mb']:.0f} |"
        lines.append(f"| {label} | {r['n']} | " + " | ".join(cells) + mem)
    return "\n".join(lines)


def main(models: dict[str, str], ns: dict[str, list[int]], budget: float, threads: int) -> list[dict]:
    rows = []
    for label, spec in models.items():
        for n in ns[label]:
            r = _subprocess(spec, n, budget, threads)
            r["label"] = label
            rows.append(r)
            times = ", ".join(f"{k} {v:.2f} s" for k, v in r["times"].items())
            print(f"{label} N={n}: {times}", file=sys.stderr)
    print(f"machine: {machine()}; torch threads {threads}")
    print(table(rows))
    return rows


def _cli() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        spec, n, budget, threads = sys.argv[2], int(sys.argv[3]), float(sys.argv[4]), int(sys.argv[5])
        print(json.dumps(measure(spec, n, budget, threads)))
        return
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default="default",
                   help="a trained model (name or path), or config:NAME for random weights "
                   "(default: default)")
    p.add_argument("--n", type=int, nargs="+", default=[2, 4, 8, 16, 32])
    p.add_argument("--paper", action="store_true", help="also the paper-size config with random weights")
    p.add_argument("--paper-n", type=int, nargs="+", default=[2, 4, 8])
    p.add_argument("--budget", type=float, default=120.0, help="skip samplers estimated above this (s)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--json", default=None, help="also write the rows here")
    args = p.parse_args()
    models, ns = {args.model: args.model}, {args.model: args.n}
    if args.paper:
        models["paper"], ns["paper"] = "config:paper", args.paper_n
    rows = main(models, ns, args.budget, args.threads)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2) + "\n")


if __name__ == "__main__":
    _cli()
