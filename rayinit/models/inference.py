"""The inference API: ``predict_cameras`` loads a ray model (``rayinit.models.loading``) and predicts
the cameras of N >= 2 images of one object, optionally guided by matches (``rayinit.guidance``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from rayinit.guidance import RayGuide, refine_cameras
from rayinit.models.loading import load_model
from rayinit.models.raymodel import INTRINSICS, RayModel, prepare_inputs, rays_to_prediction


def predict_cameras(images, boxes=None, model: str | Path | RayModel = "default", method: str = "diffusion",
                    samples: int = 1, device: str | torch.device = "cpu", seed: int = 0,
                    steps: int | None = None, robust: bool = True, intrinsics: str = "centred",
                    matches=None, guidance: str | dict = "default",
                    sampler_guidance: str | dict | None = "sampler") -> list[dict]:
    """Cameras for N >= 2 images of one object: a list of predictions, best (lowest score) first.

    Each: "R" (N, 3, 3), "t" (N, 3) world-to-camera OpenCV in the model's normalised world (camera 0
    ~ R = I, |t_0| ~ 1); "K" (N, 3, 3) in pixels of each ORIGINAL image; "score" (see
    ``rays_to_prediction``; NaN for the R+T baseline); "rays"; "crop_boxes"; "image_sizes".
    ``method`` "diffusion" (DDPM to t = 29, or DDIM with ``steps``) or "regression" (one step; always
    used by ray-regression models); ``samples`` x_T draws from ``seed``, batched. A sample whose rays
    admit no camera (degenerate) is dropped with a warning; RuntimeError if all are. ``intrinsics``
    "centred" puts each principal point at its image centre (the robust default, see
    ``rays_to_prediction``), "free" fits the paper's full homography.

    ``matches`` {(i, j): (p (M, 2), q (M, 2))} in ORIGINAL-image pixels (rayinit's convention, as
    ``rayinit.epipolar``) turn on match guidance (``rayinit.guidance``): every x0 prediction of the
    sampler goes through ``RayGuide`` with ``sampler_guidance`` (a conf name or dict; None: no guidance
    inside the sampler), then each sample's cameras get a final ``refine_cameras`` pass with
    ``guidance``. Guided predictions hold the guided cameras and their rays, "energy" and
    "energy_per_image" (N,), and "score" = energy, so the first one has the lowest energy.
    """
    import warnings

    net = load_model(model, device)
    if method not in ("diffusion", "regression"):
        raise ValueError(f"method must be 'diffusion' or 'regression', got {method!r}")
    if not isinstance(samples, int) or samples < 1:
        raise ValueError(f"samples must be a positive int, got {samples!r}")
    if steps is not None and (not isinstance(steps, int) or steps < 1):
        raise ValueError(f"steps must be None or a positive int, got {steps!r}")
    if intrinsics not in INTRINSICS:
        raise ValueError(f"intrinsics must be one of {INTRINSICS}, got {intrinsics!r}")
    inputs = prepare_inputs(images, boxes, net.config["image_size"], net.grid)
    extra = {"crop_boxes": inputs["crop_boxes"].numpy(), "image_sizes": inputs["image_sizes"].numpy()}
    generator = torch.Generator().manual_seed(int(seed))
    crops = inputs["images"].to(device)
    if net.mode == "rt":
        ndc = inputs["ndc"].float()
        R, t, K = net.predict_rt(ndc, inputs["crop_boxes"], images=crops, generator=generator)
        cams = {k: v.double().cpu().numpy() for k, v in (("R", R), ("t", t), ("K", K))}
        preds = [{**cams, "score": float("nan"), "rays": None, **extra}]
        return preds if matches is None else _guided(preds, matches, guidance, net.grid, seed)
    if net.mode == "regression":
        method = "regression"
    guide = None
    if matches is not None and sampler_guidance is not None:
        guide = RayGuide(inputs["crop_boxes"], inputs["image_sizes"], net.grid, matches, sampler_guidance,
                         net.to_internal_rays, net.from_internal_rays,
                         torch.Generator().manual_seed(int(seed)))
    rays = net.sample(inputs["ndc"].float(), images=crops, samples=samples, method=method, steps=steps,
                      generator=generator, guide=guide)
    rays = net.to_internal_rays(rays.float())
    preds, errors = [], []
    for k in range(samples):
        try:
            preds.append({**rays_to_prediction(rays[k], inputs["crop_boxes"], net.grid, robust,
                                               inputs["image_sizes"], intrinsics), **extra})
        except ValueError as err:
            errors.append(f"sample {k}: {err}")
    if errors:
        warnings.warn("dropped degenerate samples: " + "; ".join(errors), RuntimeWarning, stacklevel=2)
    if not preds:
        raise RuntimeError("the model's rays admit no pinhole camera for any sample: " + "; ".join(errors))
    if matches is not None:
        preds = _guided(preds, matches, guidance, net.grid, seed)
    return sorted(preds, key=lambda p: p["score"])


def _guided(preds: list[dict], matches, conf: str | dict, grid: int, seed: int) -> list[dict]:
    """Predictions (world-to-camera OpenCV R, t; K in original pixels) -> the same after a final
    ``refine_cameras`` pass on ``matches``, batched over the predictions; rays re-rendered; "start"
    holds the cameras and rays before the pass ({"R", "t", "rays"})."""
    from rayinit import geometry

    R, t, K = (torch.as_tensor(np.stack([p[k] for p in preds])) for k in ("R", "t", "K"))
    out = refine_cameras(R, t, K, matches, conf, torch.Generator().manual_seed(int(seed)))
    guided = []
    for k, p in enumerate(preds):
        boxes = torch.as_tensor(p["crop_boxes"], dtype=torch.float64)
        rays = None if p["rays"] is None else geometry.cameras_to_rays(out.R[k], out.t[k], K[k], boxes, grid)
        energy = float(out.energy[k])
        start = {"R": p["R"], "t": p["t"], "rays": p["rays"]}
        guided.append({**p, "R": out.R[k].numpy(), "t": out.t[k].numpy(), "score": energy, "energy": energy,
                       "energy_per_image": out.per_image[k].numpy(), "start": start,
                       "rays": None if rays is None else rays.numpy()})
    return guided
