"""Ray diffusion ("Cameras as Rays", ICLR 2024): the ray DiT's rays denoised from noise, deterministic
DDPM to the model's stop step or DDIM with ``steps`` steps, then the cameras fitted to them; the match
guidance of ``rayinit.guidance`` inside the sampler and on the cameras after it.
"""

from __future__ import annotations

import numpy as np

LABEL = "ray diffusion"
confs = {
    # steps: DDIM steps (None: DDPM to the model's stop step); sampler / final: the ``rayinit.guidance``
    # confs of the steps after every x0 prediction and of the final pass on each sample (None: not done)
    "default": {"model": "default", "samples": 1, "device": "cpu", "seed": 0, "steps": None,
                "sampler": None, "final": None},
}


def predict(images: list[np.ndarray], boxes: list | None, conf: dict, matches: dict | None) -> list[dict]:
    """Predictions (R, t world-to-camera OpenCV in the model's normalised world, K in pixels of
    ``images``), best first: ``rayinit.models.predict_cameras`` with the diffusion sampler (a
    ray-regression model takes its one step)."""
    from rayinit.models import predict_cameras

    return predict_cameras(images, boxes=boxes, model=conf["model"], method="diffusion",
                           samples=conf["samples"], device=conf["device"], seed=conf["seed"],
                           steps=conf["steps"], matches=matches, guidance=conf["final"],
                           sampler_guidance=conf["sampler"])
