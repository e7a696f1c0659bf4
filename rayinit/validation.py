"""Validation on a held-out split: rotation@15 and camera-centre@0.1 per number of images N.

The split is a fixed set of scenes, each with ``views`` views: procedural scenes (of scene ``style``) of seeds
``seed .. seed + scenes - 1`` (``rayinit.data.synthetic.synthesize``, rendered in memory; the training
scenes use 63-bit seeds, disjoint from these), or the scene folders under ``root`` (written once by
``rayinit synth`` with the same seeds when ``root`` is missing and ``write_missing``). For every N in
``n_views``, scene and draw d < ``draws``, N of the views are drawn by a generator seeded with
(seed, scene, N, d) (view 0 of the draw is the reference), cropped without jitter, and predicted.

Metric keys (fractions in [0, 1]; see ``metric_keys``): ``rot@15_N{n}``, ``cc@0.1_N{n}`` per N and
their means over N ``rot@15_mean``, ``cc@0.1_mean``. ``evaluate`` also returns ``"seconds"`` and
``"per_n"`` (every metric of ``rayinit.metrics.evaluate_cameras`` averaged per N, plus ``failures``).

    python -m rayinit.validation --model rayinit/weights/default --scenes 20 --json out.json
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

from rayinit.data import STYLES

DEFAULT_CONF: dict = {
    "root": None,  # None: render in memory; else a folder of scene folders (rayinit synth output)
    "split": None,  # a split file (configs/splits name or path): its validation scenes instead of root
    "write_missing": True,  # write ``root`` with rayinit synth if it does not exist
    "scenes": 10,
    "seed": 0,
    "views": 8,
    "render_size": 224,
    "style": "floating",  # synthetic scenes: "floating" | "capture" (rayinit.data.synthetic)
    "n_views": [2, 3, 4, 5, 6, 7, 8],
    "draws": 1,
    "method": "auto",  # "auto" (the model's own: DDPM for diffusion) | "diffusion" | "regression"
    "steps": None,  # diffusion: None = deterministic DDPM to stop_t; k = DDIM with k steps
    "stop_t": None,  # None: the model config's
    "sample_seed": 0,
    "robust": True,
    "intrinsics": "centred",  # rays -> cameras: "centred" (principal point at the image centre) | "free"
}


def resolve_conf(conf: dict | None) -> dict:
    """Validation settings with defaults; ValueError on unknown entries."""
    out = copy.deepcopy(DEFAULT_CONF)
    for key, value in (conf or {}).items():
        if key not in out:
            raise ValueError(f"unknown validation entry {key!r} (known: {sorted(out)})")
        out[key] = copy.deepcopy(value)
    if out["method"] not in ("auto", "diffusion", "regression"):
        raise ValueError(f"validation method must be auto, diffusion or regression, got {out['method']!r}")
    from rayinit.models.raymodel import INTRINSICS

    if out["intrinsics"] not in INTRINSICS:
        raise ValueError(f"validation intrinsics must be one of {INTRINSICS}, got {out['intrinsics']!r}")
    if out["style"] not in STYLES:
        raise ValueError(f"validation style must be one of {STYLES}, got {out['style']!r}")
    if max(out["n_views"]) > out["views"] or min(out["n_views"]) < 2:
        raise ValueError(f"validation n_views {out['n_views']} must lie in 2..views={out['views']}")
    return out


def metric_keys(conf: dict | None = None) -> list[str]:
    """The documented scalar keys of ``evaluate``'s result, in order."""
    ns = resolve_conf(conf)["n_views"]
    return ([f"rot@15_N{n}" for n in ns] + [f"cc@0.1_N{n}" for n in ns] + ["rot@15_mean", "cc@0.1_mean"])


def load_scenes(conf: dict | None = None) -> list[dict]:
    """The split's scenes: [{"name", "images" (list of (H, W, 3) uint8), "cameras", "boxes"}]."""
    conf = resolve_conf(conf)
    if conf["split"] is not None:
        from rayinit.data.splits import load_split

        return _folder_scenes(load_split(conf["split"]).validation[: conf["scenes"]], conf)
    if conf["root"] is None:
        from rayinit.data.synthetic import synthesize

        scenes = []
        for k in range(conf["scenes"]):
            v = synthesize(conf["seed"] + k, conf["views"], size=conf["render_size"], style=conf["style"])
            boxes = [None if np.isnan(b).any() else b for b in v.boxes]
            scenes.append({"name": f"synth-{conf['seed'] + k}", "images": list(v.images),
                           "cameras": v.cameras, "boxes": boxes, "masks": None})
        return scenes
    root = Path(conf["root"])
    if not root.exists():
        if not conf["write_missing"]:
            raise FileNotFoundError(f"validation root not found: {root}")
        from rayinit import synth

        synth.main(root, conf["scenes"], conf["views"], conf["seed"], size=conf["render_size"],
                   style=conf["style"])
    from rayinit.data.scene_dataset import find_scenes

    return _folder_scenes(find_scenes(root)[: conf["scenes"]], conf)


def _folder_scenes(folders: list[Path], conf: dict) -> list[dict]:
    from rayinit.data.scene_dataset import load_views, masks_beside
    from rayinit.io import read_scene
    from rayinit.io.bboxes import read_bboxes

    scenes = []
    for folder in folders:
        scene = read_scene(folder)
        if len(scene) < max(conf["n_views"]):
            continue
        scene.masks = masks_beside(folder, scene)
        ids = list(range(len(scene)))
        images, masks, cams = load_views(scene, ids)
        boxes = read_bboxes(folder / "bboxes.json", scene.images, strict=False)
        scenes.append({"name": folder.name, "images": images, "cameras": cams, "boxes": boxes,
                       "masks": masks})
    if not scenes:
        raise ValueError(f"{', '.join(map(str, folders))}: no scene with >= {max(conf['n_views'])} views")
    return scenes


def draw_sample(scene: dict, n: int, draw: int, conf: dict, image_size: int, grid: int, index: int) -> dict:
    """The (N = n, draw) sample of scene ``index``: ``make_sample`` of a seeded view subset, no jitter."""
    from rayinit.data.crops import CropConfig
    from rayinit.data.scene_dataset import make_sample

    rng = np.random.default_rng([conf["seed"], index, n, draw, 5])
    ids = rng.choice(len(scene["images"]), n, replace=False).tolist()
    def pick(xs: list | None) -> list | None:
        return None if xs is None else [xs[i] for i in ids]

    return make_sample([scene["images"][i] for i in ids], scene["cameras"].subset(ids), scene["name"],
                       bboxes=pick(scene["boxes"]), masks=pick(scene["masks"]),
                       crop=CropConfig(size=image_size), grid=grid, view_ids=ids)


@torch.no_grad()
def predict(model, sample: dict, conf: dict, device: torch.device | str,
            generator: torch.Generator | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) predicted for one sample dict (world-to-camera, any world frame)."""
    from rayinit.models import rays_to_prediction

    images = sample["images"].to(device)
    ndc = sample["ndc"].to(device)
    if model.mode == "rt":
        R, t, _ = model.predict_rt(ndc, sample["crop_boxes"].to(device), images=images, generator=generator)
        return R.double().cpu().numpy(), t.double().cpu().numpy()
    method = conf["method"]
    if method == "auto":
        method = "regression" if model.mode == "regression" else "diffusion"
    rays = model.sample(ndc, images=images, method=method, steps=conf["steps"], stop_t=conf["stop_t"],
                        generator=generator)
    rays = model.to_internal_rays(rays.float())
    pred = rays_to_prediction(rays[0], sample["crop_boxes"], model.grid, robust=conf["robust"],
                              image_sizes=sample["image_sizes"], intrinsics=conf["intrinsics"])
    return pred["R"], pred["t"]


def evaluate(model, conf: dict | None = None, scenes: list[dict] | None = None,
             device: torch.device | str | None = None, progress: bool = False) -> dict:
    """Validate ``model`` (a RayModel or anything ``load_model`` takes); see the module docstring."""
    from rayinit.metrics import evaluate_cameras
    from rayinit.models import load_model

    conf = resolve_conf(conf)
    if not isinstance(model, torch.nn.Module):
        model = load_model(model, device or "cpu")
    device = device or model.device
    scenes = load_scenes(conf) if scenes is None else scenes
    was_training = model.training
    model.eval()
    t0 = time.perf_counter()
    out: dict = {"per_n": {}}
    jobs = [(n, k, d) for n in conf["n_views"] for k in range(len(scenes)) for d in range(conf["draws"])]
    if progress:
        from tqdm import tqdm

        jobs = tqdm(jobs, desc="validate", unit="sample", file=sys.stderr)
    per_n: dict[int, list[dict]] = {n: [] for n in conf["n_views"]}
    for n, k, d in jobs:
        sample = draw_sample(scenes[k], n, d, conf, model.config["image_size"], model.grid, k)
        gen = torch.Generator().manual_seed(conf["sample_seed"] * 1_000_003 + k * 101 + n * 7 + d)
        try:
            R, t = predict(model, sample, conf, device, gen)
            res = evaluate_cameras(R, t, sample["R"].double(), sample["t"].double())
            res["failures"] = 0.0
        except (ValueError, RuntimeError, np.linalg.LinAlgError):  # rays that admit no camera
            eye = np.tile(np.eye(3), (n, 1, 1))
            res = evaluate_cameras(eye, np.zeros((n, 3)), sample["R"].double(), sample["t"].double(),
                                   valid=np.zeros(n, bool))
            res["failures"] = 1.0
        per_n[n].append({k2: v for k2, v in res.items() if isinstance(v, float)})
    for n, rows in per_n.items():
        out["per_n"][n] = {key: float(np.mean([r[key] for r in rows])) for key in rows[0]}
        out[f"rot@15_N{n}"] = out["per_n"][n]["rot@15"]
        out[f"cc@0.1_N{n}"] = out["per_n"][n]["cc@0.1"]
    out["rot@15_mean"] = float(np.mean([out[f"rot@15_N{n}"] for n in conf["n_views"]]))
    out["cc@0.1_mean"] = float(np.mean([out[f"cc@0.1_N{n}"] for n in conf["n_views"]]))
    out["seconds"] = time.perf_counter() - t0
    out["samples"] = sum(len(r) for r in per_n.values())
    if was_training:
        model.train()
    return out


def format_table(results: dict[str, dict], conf: dict | None = None) -> str:
    """A markdown table: one row per model name, rot@15 / cc@0.1 per N."""
    ns = resolve_conf(conf)["n_views"]
    head = "| model | metric | " + " | ".join(f"N={n}" for n in ns) + " | mean |"
    lines = [head, "|" + "---|" * (len(ns) + 3)]
    for name, res in results.items():
        for metric in ("rot@15", "cc@0.1"):
            vals = " | ".join(f"{100 * res[f'{metric}_N{n}']:.1f}" for n in ns)
            lines.append(f"| {name} | {metric} | {vals} | {100 * res[f'{metric}_mean']:.1f} |")
    return "\n".join(lines)


def main(conf: dict | None, models: dict[str, str | os.PathLike], out_json: str | os.PathLike | None = None,
         device: str = "cpu", progress: bool = True) -> dict[str, dict]:
    """Validate several models on the same split; print a table; optionally write JSON."""
    conf = resolve_conf(conf)
    scenes = load_scenes(conf)
    results = {}
    for name, path in models.items():
        res = evaluate(path, conf, scenes=scenes, device=device, progress=progress)
        results[name] = res
        print(f"{name}: rot@15 {res['rot@15_mean']:.3f}, cc@0.1 {res['cc@0.1_mean']:.3f} "
              f"({res['samples']} samples, {res['seconds']:.0f} s)", file=sys.stderr)
    print(format_table(results, conf))
    if out_json:
        text = json.dumps({"conf": conf, "results": results}, indent=2, default=str)
        Path(out_json).write_text(text + "\n")
    return results


def _cli(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m rayinit.validation", description=__doc__.splitlines()[0])
    p.add_argument("--model", action="append", required=True, metavar="[NAME=]PATH",
                   help="model (safetensors stem, name or reference folder); repeat for several")
    p.add_argument("--config", default=None,
                   help="JSON with validation settings (a train config's 'val' works)")
    p.add_argument("--scenes", type=int, default=None)
    p.add_argument("--draws", type=int, default=None)
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--root", default=None, help="scene folders (rayinit synth output) instead of in-memory")
    p.add_argument("--method", default=None, choices=("auto", "diffusion", "regression"))
    p.add_argument("--steps", type=int, default=None, help="DDIM steps (default: full DDPM)")
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--device", default="cpu")
    p.add_argument("--json", default=None, help="write the results here")
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    conf = {}
    if args.config:
        raw = json.loads(Path(args.config).read_text())
        conf = raw.get("val", raw)
    for key in ("scenes", "draws", "seed", "root", "method", "steps"):
        if getattr(args, key) is not None:
            conf[key] = getattr(args, key)
    models = {}
    for spec in args.model:
        name, _, path = spec.rpartition("=")
        models[name or Path(path).name] = path
    main(conf, models, args.json, args.device)
    return 0


if __name__ == "__main__":
    sys.exit(_cli())
