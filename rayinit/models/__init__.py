"""Ray diffusion models: backbones, the ray DiT, the diffusion sampler and the inference API.

    from rayinit.models import load_model, predict_cameras
    preds = predict_cameras(["a.jpg", "b.jpg", "c.jpg"], boxes=None, model="default")
    R, t, K = preds[0]["R"], preds[0]["t"], preds[0]["K"]   # best sample first

Names load on first use (PEP 562): importing the package costs nothing, and ``check_model`` does not
import torch, so a run that SfM completes never loads it.
"""

from __future__ import annotations

import importlib

_WHERE = {  # public name -> its module
    "DenseSift": "dense_sift", "DinoV2": "backbones", "SmallCNN": "backbones",
    "load_dinov2_state_dict": "backbones", "EfficientNetBackbone": "efficientnet",
    "NoiseScheduler": "diffusion", "ddim_sample": "diffusion", "ddpm_sample": "diffusion", "RayDiT": "dit",
    "check_model": "files", "check_device": "loading", "load_model": "loading",
    "predict_cameras": "inference",
    **{name: "raymodel" for name in ("RayModel", "build_model", "count_parameters", "prepare_inputs",
                                     "rays_to_prediction", "resolve_config", "save_model")},
}
__all__ = sorted(_WHERE)


def __getattr__(name: str):
    if name not in _WHERE:
        raise AttributeError(f"module 'rayinit.models' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"rayinit.models.{_WHERE[name]}"), name)
    globals()[name] = value
    return value
