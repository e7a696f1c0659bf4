"""Ray regression ("Cameras as Rays", ICLR 2024): the ray DiT's rays in one step from noise at the last
timestep, then the cameras fitted to them (an R+T model predicts its cameras directly); the match guidance
of ``rayinit.guidance`` on that step's rays and on the cameras after it.
"""

from __future__ import annotations

import numpy as np

LABEL = "ray regression"
confs = {
    # sampler / final: the ``rayinit.guidance`` confs of the steps on the regressed rays and of the final
    # pass on each sample (None: not done)
    "default": {"model": "default_regression", "samples": 1, "device": "cpu", "seed": 0,
                "sampler": None, "final": None},
}


def predict(images: list[np.ndarray], boxes: list | None, conf: dict, matches: dict | None) -> list[dict]:
    """Predictions (R, t world-to-camera OpenCV in the model's normalised world, K in pixels of
    ``images``), best first: ``rayinit.models.predict_cameras`` with one regression step."""
    from rayinit.models import predict_cameras

    return predict_cameras(images, boxes=boxes, model=conf["model"], method="regression",
                           samples=conf["samples"], device=conf["device"], seed=conf["seed"],
                           matches=matches, guidance=conf["final"], sampler_guidance=conf["sampler"])
