"""Loading ray models for inference: own files, shipped names, reference checkpoints.

``load_model`` takes a RayModel, ``x.safetensors`` (or its stem) with ``x.json`` beside it (written by
``rayinit.models.raymodel.save_model``), a reference RayDiffusion model folder or ``.pth``
(``rayinit.models.reference``), or a shipped name under ``rayinit/weights``. This module sits above
both ``raymodel`` and ``reference``; neither imports it. Predicting cameras with a loaded model:
``rayinit.models.inference``.
"""

from __future__ import annotations

from pathlib import Path

import torch

# WEIGHTS_DIR and check_model lived here: importable from here still
from rayinit.models.files import WEIGHTS_DIR, check_model, model_info, safetensors_path  # noqa: F401
from rayinit.models.raymodel import RayModel, load_state_dict_strict
from rayinit.models.reference import load_reference


def _load_safetensors_model(weights: Path, device: str | torch.device) -> RayModel:
    from safetensors.torch import load_file

    info = model_info(weights)
    try:
        model = RayModel(info["config"])
    except (TypeError, KeyError, RuntimeError) as err:  # ValueError already names the entry
        raise ValueError(f"{weights.with_suffix('.json')}: invalid model config ({type(err).__name__}: {err})"
                         ) from None
    try:
        state = load_file(str(weights))
    except Exception as err:  # safetensors raises SafetensorError (or OSError) for damaged files
        raise ValueError(f"{weights}: not a readable .safetensors file ({err})") from None
    load_state_dict_strict(model, state, str(weights))
    model.training_info = info.get("training", {})
    return model.to(device).eval()


def check_device(device: str | torch.device) -> torch.device:
    """``device`` as a torch.device that works here; ValueError (one line) for a malformed name or a
    device this machine or this torch build lacks (e.g. cuda without a GPU)."""
    try:
        dev = torch.device(device)
        torch.empty(0, device=dev)
    except (RuntimeError, AssertionError, ValueError, TypeError) as err:
        reason = str(err).strip().split(". ")[0][:160] or type(err).__name__
        raise ValueError(f"device {str(device)!r} is not usable here ({reason})") from None
    return dev


def load_model(name_or_path: str | Path | RayModel = "default",
               device: str | torch.device = "cpu") -> RayModel:
    """A model for inference, in eval mode on ``device``, from:

    - a RayModel (moved to ``device``);
    - ``x.safetensors`` (or its stem ``x``) with its config ``x.json`` beside it (``save_model``);
    - a reference RayDiffusion checkpoint: its model folder (``models/co3d_diffusion``, holding
      ``checkpoints/*.pth`` and ``hydra/config.yaml``) or a ``.pth`` inside it (see reference.py);
    - a name, resolved to ``rayinit/weights/<name>.safetensors`` (the shipped ``default``).
    """
    device = check_device(device)
    if isinstance(name_or_path, RayModel):
        return name_or_path.to(device).eval()
    weights = safetensors_path(name_or_path)
    if weights is None:
        return load_reference(Path(name_or_path), device=device)
    return _load_safetensors_model(weights, device)
