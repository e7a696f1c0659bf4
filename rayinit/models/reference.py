"""Loading the reference RayDiffusion release (``co3d_diffusion``, ``co3d_regression``) into rayinit.

Layout of a released model folder::

    models/co3d_diffusion/checkpoints/ckpt_00450000.pth   # dict, the weights under "state_dict"
    models/co3d_diffusion/hydra/config.yaml               # hydra config (model.depth, ...)

``state_dict`` keys: ``ray_predictor.*`` (the DiT), ``feature_extractor.model.*`` (DINOv2 ViT-S/14,
its own names) and ``noise_scheduler.{betas, alphas, alphas_cumprod}``; they map 1:1 onto
``RayModel`` (same module names), every key used, every shape checked.

Conventions of the reference and what rayinit does with them:

- Input crops are fed to DINOv2 in [-1, 1] as they are (no ImageNet normalisation): input_norm "none".
- The NDC input channels are the cells' PyTorch3D NDC in the uncropped image (+X left, +Y up,
  s = min(W, H)), top-left cell first, rows along y: exactly ``geometry.ndc_coordinates``.
- Rays are world-frame Pluecker rays through the same cell centres (d through the cell's full-image
  pixel, m = c x d), so only the world frame differs: the reference normalises scenes so camera 0
  has R_p3d = I, i.e. R_opencv = diag(-1, -1, 1). rayinit's normalised world has camera 0 at R = I,
  X_rayinit = diag(-1, -1, 1) X_reference, so directions and moments are multiplied by
  diag(-1, -1, 1) (a proper rotation: moments transform like directions); origin (closest point to
  the optical axes) and scale (|t_0| = 1) agree. ``RayModel.to_internal_rays`` applies this, then
  ``geometry.rays_to_cameras*`` give OpenCV world-to-camera R, t and K in original-image pixels.
- Diffusion: x0-prediction (``model.pred_x0``), deterministic DDPM, x0 at 0-based t = 29 (the demo's
  index 70). Regression: t = T-1 = 99 (as trained; the reference inference passes t = 100) with
  x_T ~ N(0, I).
"""

from __future__ import annotations

import re
from pathlib import Path

import torch

from rayinit.models.diffusion import NoiseScheduler
from rayinit.models.raymodel import RayModel, load_state_dict_strict

PREFIXES = ("ray_predictor.", "feature_extractor.model.", "noise_scheduler.")


def parse_simple_yaml(text: str) -> dict:
    """Nested ``key: value`` mappings by indentation (hydra's config.yaml): ints, floats, bools,
    null and (quoted) strings; comments dropped. Block-list items are skipped and inline lists kept
    as strings (no field rayinit reads is a list)."""
    root: dict = {}
    stack: list[tuple[int, dict]] = [(-1, root)]
    for raw in text.splitlines():
        line = re.sub(r"\s+#.*$", "", raw).rstrip()
        if not line.strip() or line.lstrip().startswith(("#", "- ")) or line.strip() == "-":
            continue
        indent = len(line) - len(line.lstrip())
        key, sep, value = line.strip().partition(":")
        if not sep:
            raise ValueError(f"cannot parse config line: {raw!r}")
        while stack[-1][0] >= indent:
            stack.pop()
        parent = stack[-1][1]
        value = value.strip()
        if value == "":
            parent[key] = {}
            stack.append((indent, parent[key]))
        else:
            parent[key] = _scalar(value)
    return root


def _scalar(v: str):
    if len(v) >= 2 and v[0] == v[-1] and v[0] in "\"'":
        return v[1:-1]
    low = v.lower()
    if low in ("true", "false"):
        return low == "true"
    if low in ("null", "~", "none"):
        return None
    for cast in (int, float):
        try:
            return cast(v)
        except ValueError:
            pass
    return v


def find_reference_files(path: str | Path) -> tuple[Path, Path]:
    """Model folder or a .pth in its checkpoints/ -> (checkpoint, hydra/config.yaml); the newest
    ``checkpoints/*.pth`` (sorted by name) for a folder."""
    path = Path(path)
    if path.is_dir():
        ckpts = sorted((path / "checkpoints").glob("*.pth"))
        if not ckpts:
            raise FileNotFoundError(f"no checkpoints/*.pth in the reference model folder {path}")
        ckpt, folder = ckpts[-1], path
    else:
        if not path.is_file():
            raise FileNotFoundError(f"reference checkpoint not found: {path}")
        ckpt, folder = path, path.parent.parent if path.parent.name == "checkpoints" else path.parent
    config = folder / "hydra" / "config.yaml"
    if not config.is_file():
        raise FileNotFoundError(f"reference config not found: {config} (the release keeps it in hydra/ "
                                "beside checkpoints/)")
    return ckpt, config


def reference_config(cfg: dict, name: str = "reference") -> dict:
    """The reference hydra config -> a rayinit model config (the ``paper`` architecture)."""
    model, sched = cfg.get("model", {}), cfg.get("noise_scheduler", {})
    training = cfg.get("training", {})
    if model.get("feature_extractor", "dino") != "dino":
        raise ValueError(f"unsupported reference feature extractor {model.get('feature_extractor')!r}")
    if not model.get("append_ndc", True):
        raise ValueError("reference models without NDC input (append_ndc: False) are not supported")
    if sched.get("type", "linear") != "linear":
        raise ValueError(f"unsupported reference noise schedule {sched.get('type')!r}")
    grid = int(model.get("num_patches_x", 16))
    if int(model.get("num_patches_y", grid)) != grid:
        raise ValueError("reference models with a non-square ray grid are not supported")
    regression = bool(training.get("regression", False))
    return {
        "name": name,
        "mode": "regression" if regression else "diffusion",
        "prediction": "x0" if (model.get("pred_x0", False) or regression) else "eps",
        "image_size": 14 * grid,
        "grid": grid,
        "ray_frame": "pytorch3d",
        "backbone": {"name": "dinov2", "input_norm": "none"},
        "transformer": {"hidden": 1152, "depth": int(model.get("depth", 16)), "heads": 16, "mlp_ratio": 4.0,
                        "max_images": int(model.get("num_images", 8))},
        "diffusion": {"max_timesteps": int(sched.get("max_timesteps", 100)),
                      "beta_start": float(sched.get("beta_start", 1e-4)),
                      "beta_end": float(sched.get("beta_end", 0.2)), "stop_t": 29},
    }


def read_reference_state_dict(ckpt: str | Path) -> dict[str, torch.Tensor]:
    """The ``state_dict`` of a reference .pth (tensors only; optimizer state etc. is ignored)."""
    data = torch.load(str(ckpt), map_location="cpu", weights_only=True)
    sd = data.get("state_dict") if isinstance(data, dict) else None
    if not isinstance(sd, dict):
        raise ValueError(f"{ckpt}: no 'state_dict' entry; not a RayDiffusion checkpoint")
    bad = sorted(k for k in sd if not k.startswith(PREFIXES))
    if bad:
        raise ValueError(f"{ckpt}: unexpected keys outside {PREFIXES}: {bad[:12]}")
    return sd


def load_reference(path: str | Path, device: str | torch.device = "cpu") -> RayModel:
    """A released reference model folder (or its .pth) -> RayModel in eval mode on ``device``."""
    ckpt, config = find_reference_files(path)
    name = f"reference:{config.parent.parent.name}"
    cfg = reference_config(parse_simple_yaml(config.read_text()), name=name)
    model = RayModel(cfg)
    sd = read_reference_state_dict(ckpt)
    load_state_dict_strict(model, sd, str(ckpt))
    expected = NoiseScheduler(cfg["diffusion"]["max_timesteps"], cfg["diffusion"]["beta_start"],
                              cfg["diffusion"]["beta_end"])
    for name in ("betas", "alphas_cumprod"):
        stored, implied = getattr(model.noise_scheduler, name), getattr(expected, name)
        if not torch.allclose(stored, implied, rtol=1e-4, atol=1e-7):
            raise ValueError(f"{ckpt}: noise_scheduler.{name} differs from the schedule in {config}")
    model.training_info = {"source": str(ckpt), "config": str(config)}
    return model.to(device).eval()
