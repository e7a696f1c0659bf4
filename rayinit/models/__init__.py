"""Ray diffusion models: backbones, the ray DiT, the diffusion sampler and the inference API.

    from rayinit.models import load_model, predict_cameras
    preds = predict_cameras(["a.jpg", "b.jpg", "c.jpg"], boxes=None, model="default")
    R, t, K = preds[0]["R"], preds[0]["t"], preds[0]["K"]   # best sample first
"""

from rayinit.models.backbones import DinoV2, SmallCNN, load_dinov2_state_dict
from rayinit.models.diffusion import NoiseScheduler, ddim_sample, ddpm_sample
from rayinit.models.dit import RayDiT
from rayinit.models.loading import check_device, check_model, load_model, predict_cameras
from rayinit.models.raymodel import (
    RayModel,
    build_model,
    count_parameters,
    prepare_inputs,
    rays_to_prediction,
    resolve_config,
    save_model,
)
from rayinit.models.sift import DenseSift

__all__ = [
    "DenseSift",
    "DinoV2",
    "NoiseScheduler",
    "RayDiT",
    "RayModel",
    "SmallCNN",
    "build_model",
    "check_device",
    "check_model",
    "count_parameters",
    "ddim_sample",
    "ddpm_sample",
    "load_dinov2_state_dict",
    "load_model",
    "predict_cameras",
    "prepare_inputs",
    "rays_to_prediction",
    "resolve_config",
    "save_model",
]
