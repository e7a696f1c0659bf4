"""Learned camera predictors, one module each, run by name (``predict``): R, t world-to-camera OpenCV in
the model's normalised world, K in pixels of the images given. ``rayinit run --method`` and the fallback
stage's conf ``method`` name one, and the benchmark runs each as a method of its own; a new predictor is
one new module here and its name in ``NAMES``.

Every module defines ``LABEL`` (its row in the benchmark's tables), ``confs["default"]`` (every setting
it reads: ``model``, the shipped model trained for it, ``samples``, ``device``, ``seed`` and its own) and
``predict(images, boxes, conf, matches)``: ``images`` the (H, W, 3) uint8 RGB arrays of N >= 2 images
of one object, ``boxes`` their object boxes in those pixels (None, or None per image: centre crops),
``matches`` {(i, j): (p (M, 2), q (M, 2))} in those pixels or None; it returns the predictions, best
first: dicts with "R" (N, 3, 3), "t" (N, 3), "K" (N, 3, 3), "score" (lower is better), "rays" (or None),
"crop_boxes" and "image_sizes" (``rayinit.models.predict_cameras``'s). A module imports torch only when
it predicts.
"""

from __future__ import annotations

from types import ModuleType

import numpy as np

from rayinit.extractors import plugin

NAMES = ("diffusion", "regression")


def module(name: str) -> ModuleType:
    """The module of the predictor ``name`` (ValueError naming the choices for an unknown one)."""
    return plugin(__name__, NAMES, "predictor", name)


def predict(name: str, images: list[np.ndarray], boxes: list | None, conf: dict,
            matches: dict | None = None) -> list[dict]:
    """Predictions of the predictor ``name`` (R, t world-to-camera OpenCV in the model's normalised world,
    K in pixels of ``images``; best first) with ``conf`` over its ``confs["default"]``."""
    found = module(name)
    return found.predict(images, boxes, {**found.confs["default"], **conf}, matches)
