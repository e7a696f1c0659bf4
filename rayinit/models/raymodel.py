"""The full ray model: backbone + ray transformer + diffusion, its losses, sampling and checkpoints.

Modes (config ``mode``):
- "diffusion": DDPM on rays, the network predicts x0 (``prediction`` "x0"; "eps" only for reference
  checkpoints trained that way). Loss: L2 on rays over valid images, t ~ U{0..T-1} per scene.
- "regression": the same network at t = T-1 with x_T ~ N(0, I) as its ray input (as the reference:
  trained at t = T-1 on q_sample(x0, T-1), i.e. almost pure noise; sampled from pure noise).
- "rt": the R+T regression baseline: same backbone and transformer trunk (ray input zeros, t = T-1),
  a head pooling each image's tokens -> 6-D rotation, translation, log focal (see ``RTHead``).

Tensors are batched over scenes: images (B, N, 3, S, S), ndc (B, N, g*g, 2), rays (B, N, g*g, 6).
"""

from __future__ import annotations

import copy
import json
import math
import os
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from rayinit.config_files import read_json_config
from rayinit.models.backbones import DinoV2, build_backbone
from rayinit.models.diffusion import Guide, NoiseScheduler, ddim_sample, ddpm_sample, predict_x0, project_rays
from rayinit.models.dit import RayDiT
from rayinit.models.efficientnet import EfficientNetBackbone
from rayinit.models.files import strip_suffix

CONFIG_DIR = Path(__file__).resolve().parents[2] / "configs" / "model"
DINOV2_ENV = "RAYINIT_DINOV2_WEIGHTS"
PYTORCH3D_TO_INTERNAL_WORLD = torch.diag(torch.tensor([-1.0, -1.0, 1.0]))  # see reference.py

DEFAULT_CONFIG: dict = {
    "name": "unnamed",
    "mode": "diffusion",
    "prediction": "x0",
    "image_size": 224,
    "grid": 16,
    "ray_frame": "internal",
    "backbone": {"name": "cnn", "feature_dim": 256, "channels": [32, 64, 128]},
    "transformer": {"hidden": 1152, "depth": 16, "heads": 16, "mlp_ratio": 4.0, "max_images": 8},
    "diffusion": {"max_timesteps": 100, "beta_start": 1e-4, "beta_end": 0.2, "stop_t": 29},
}
_CHOICES = {"mode": ("diffusion", "regression", "rt"), "prediction": ("x0", "eps"),
            "ray_frame": ("internal", "pytorch3d")}
_BACKBONE_KEYS = {"cnn": {"name", "feature_dim", "channels", "grid"},
                  "dinov2": {"name", "weights", "input_norm", "cache_size", "image_size"},
                  "sift": {"name", "scales", "cache_size", "grid"},
                  "efficientnet": {"name", "trainable_blocks", "cache_size", "grid"}}


def resolve_config(config: dict | str | Path) -> dict:
    """A config dict, a JSON path or a name under configs/model -> a complete, validated config.

    Missing entries take ``DEFAULT_CONFIG``'s values; unknown or invalid entries raise ValueError.
    """
    if not isinstance(config, dict):
        _, config = read_json_config(config, CONFIG_DIR, "model config")
    out = copy.deepcopy(DEFAULT_CONFIG)
    for key, value in config.items():
        if key == "training":  # the trainer's settings: kept, not used by the model
            out[key] = copy.deepcopy(value)
            continue
        if key not in out:
            raise ValueError(f"unknown model config entry {key!r} (known: {sorted(out)} and 'training')")
        if isinstance(out.get(key), dict):
            if key != "backbone":
                unknown = set(value) - set(out[key])
                if unknown:
                    raise ValueError(f"unknown entries {sorted(unknown)} in model config {key!r}")
            else:
                out[key] = {}
            out[key].update(value)
        else:
            out[key] = value
    for key, allowed in _CHOICES.items():
        if out[key] not in allowed:
            raise ValueError(f"model config {key}={out[key]!r}: expected one of {allowed}")
    if out["mode"] == "regression" and out["prediction"] != "x0":
        raise ValueError("regression models predict x0")
    bb = out["backbone"]
    known = _BACKBONE_KEYS.get(bb.get("name"))
    if known is None:
        names = sorted(_BACKBONE_KEYS)
        raise ValueError(f"model config backbone name {bb.get('name')!r}: expected one of {names}")
    if set(bb) - known:
        raise ValueError(f"unknown entries {sorted(set(bb) - known)} in model config 'backbone'")
    if bb.get("name") in ("cnn", "sift", "efficientnet"):
        bb["grid"] = out["grid"]
    elif bb.get("name") == "dinov2":
        bb["image_size"] = out["image_size"]
        if out["image_size"] // 14 != out["grid"]:
            raise ValueError(f"DINOv2 at {out['image_size']} px gives a {out['image_size'] // 14} grid, "
                             f"config says grid={out['grid']}")
    return out


def rotation_6d_to_matrix(x: Tensor) -> Tensor:
    """6-D rotation representation (..., 6) -> rotation (..., 3, 3), Gram-Schmidt, rows b1, b2, b1 x b2."""
    b1 = F.normalize(x[..., :3], dim=-1)
    a2 = x[..., 3:]
    b2 = F.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1)
    return torch.stack([b1, b2, torch.linalg.cross(b1, b2, dim=-1)], dim=-2)


class RTHead(nn.Module):
    """Per image: LayerNorm, mean over its g*g tokens, MLP -> [6-D rotation | t (3) | log focal (1)].

    The focal is in units of half the crop side (crop NDC); the last layer starts at zero weights with
    a bias giving R = I, t = (0, 0, 1), f = 3 (a plausible normalised camera).
    """

    def __init__(self, hidden: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(hidden, eps=1e-6)
        self.mlp = nn.Sequential(nn.Linear(hidden, hidden), nn.SiLU(), nn.Linear(hidden, 10))
        nn.init.zeros_(self.mlp[2].weight)
        with torch.no_grad():
            self.mlp[2].bias.copy_(torch.tensor([1.0, 0, 0, 0, 1, 0, 0, 0, 1, math.log(3.0)]))

    def forward(self, h: Tensor, n_images: int) -> Tensor:
        B = h.shape[0]
        pooled = self.norm(h).reshape(B, n_images, -1, h.shape[-1]).mean(2)
        return self.mlp(pooled)  # (B, N, 10)


def _masked_mean(err: Tensor, valid: Tensor | None) -> Tensor:
    """Mean of err (B, N, ...) over entries of valid images (valid (B, N) or (B, N, P))."""
    if valid is None:
        return err.mean()
    w = valid.to(err.dtype)
    while w.ndim < err.ndim:
        w = w.unsqueeze(-1)
    w = w.expand_as(err)
    return (err * w).sum() / w.sum().clamp_min(1)


class RayModel(nn.Module):
    """Backbone (``feature_extractor``) + DiT (``ray_predictor``) + schedule (``noise_scheduler``).

    The attribute names are the reference implementation's state_dict prefixes. Construction does not
    read backbone weights (use ``build_model`` for a fresh model to train, ``load_model`` to load).
    """

    def __init__(self, config: dict | str | Path) -> None:
        super().__init__()
        self.config = resolve_config(config)
        cfg, tc, dc = self.config, self.config["transformer"], self.config["diffusion"]
        self.grid, self.mode = cfg["grid"], cfg["mode"]
        bb = dict(cfg["backbone"], weights=None)
        self.feature_extractor = build_backbone(bb)
        self.feature_dim = self.feature_extractor.feature_dim
        self.ray_predictor = RayDiT(self.feature_dim + 6 + 2, 6, cfg["grid"], tc["hidden"], tc["depth"],
                                    tc["heads"], tc["mlp_ratio"], tc["max_images"],
                                    final_layer=self.mode != "rt")
        self.noise_scheduler = NoiseScheduler(dc["max_timesteps"], dc["beta_start"], dc["beta_end"])
        self.rt_head = RTHead(tc["hidden"]) if self.mode == "rt" else None
        self.max_images = tc["max_images"]

    @property
    def T(self) -> int:
        return self.noise_scheduler.max_timesteps

    @property
    def device(self) -> torch.device:
        return self.noise_scheduler.betas.device

    # ------------------------------------------------------------------------------------------
    # network

    def features(self, images: Tensor) -> Tensor:
        """Crops (B, N, 3, S, S) in [-1, 1] -> features (B, N, g*g, C)."""
        B, N = images.shape[:2]
        f = self.feature_extractor(images.reshape(B * N, *images.shape[2:]))
        if f.shape[-2:] != (self.grid, self.grid):
            raise ValueError(f"backbone gives a {tuple(f.shape[-2:])} grid, the model needs {self.grid}")
        return f.flatten(2).transpose(1, 2).reshape(B, N, self.grid**2, self.feature_dim)

    def _trunk_input(self, feats: Tensor, x_t: Tensor, ndc: Tensor) -> Tensor:
        return torch.cat([feats, x_t.to(feats.dtype), ndc.to(feats.dtype)], dim=-1)

    def denoise(self, feats: Tensor, x_t: Tensor, ndc: Tensor, t: int | Tensor,
                valid: Tensor | None = None) -> Tensor:
        """One network call on <= max_images images: the x0 prediction (B, N, P, 6)."""
        B = feats.shape[0]
        tt = torch.as_tensor(t, device=feats.device).reshape(-1).expand(B)
        out = self.ray_predictor(self._trunk_input(feats, x_t, ndc), tt, valid)
        if self.config["prediction"] == "eps":
            ab = self.noise_scheduler.alphas_cumprod[tt].reshape(B, 1, 1, 1)
            out = (x_t - (1 - ab).sqrt() * out) / ab.sqrt()
        return out

    def denoise_minibatched(self, feats: Tensor, x_t: Tensor, ndc: Tensor, t: int,
                            generator: torch.Generator | None = None) -> Tensor:
        """``denoise`` for any N: if N > max_images, images 1..N-1 are split at random into mini-batches
        of at most max_images - 1, each run together with image 0; image 0's predictions are averaged."""
        N = feats.shape[1]
        if N <= self.max_images:
            return self.denoise(feats, x_t, ndc, t)
        perm = torch.randperm(N - 1, generator=generator) + 1
        out = torch.zeros_like(x_t)
        groups = torch.split(perm, self.max_images - 1)
        for g in groups:
            idx = torch.cat([torch.zeros(1, dtype=torch.long), g]).to(feats.device)
            pred = self.denoise(feats[:, idx], x_t[:, idx], ndc[:, idx], t)
            out[:, idx[1:]] = pred[:, 1:]
            out[:, :1] += pred[:, :1] / len(groups)
        return out

    def rt_forward(self, feats: Tensor, ndc: Tensor, valid: Tensor | None = None) -> Tensor:
        """R+T baseline: (B, N, P, C) features -> (B, N, 10) [6-D rotation | t | log focal]."""
        B, N, P, _ = feats.shape
        x = self._trunk_input(feats, torch.zeros(B, N, P, 6, device=feats.device), ndc)
        h, _ = self.ray_predictor.trunk(x, torch.full((B,), self.T - 1, device=feats.device), valid)
        return self.rt_head(h, N)

    # ------------------------------------------------------------------------------------------
    # training

    def forward(self, batch: dict, features: Tensor | None = None,
                generator: torch.Generator | None = None) -> dict[str, Tensor]:
        """Training loss for a batch dict (B, N, ...): ``images`` (or precomputed ``features``
        (B, N, g*g, C), e.g. cached for a frozen backbone), ``ndc``, ``rays`` (normalised scene),
        optional ``valid`` (B, N); the "rt" mode also needs ``R``, ``t``, ``K``, ``crop_boxes``.
        Returns {"loss": scalar, ...}."""
        feats = self.features(batch["images"]) if features is None else features
        ndc, valid = batch["ndc"], batch.get("valid")
        B = feats.shape[0]
        if self.mode == "rt":
            return self._rt_loss(self.rt_forward(feats, ndc, valid), batch, valid)
        rays = batch["rays"].to(torch.promote_types(feats.dtype, torch.float32))  # fp32 under autocast
        low = self.T - 1 if self.mode == "regression" else 0
        t = torch.randint(low, self.T, (B,), generator=generator).to(feats.device)
        noise = torch.randn(rays.shape, generator=generator).to(rays)
        x_t = self.noise_scheduler.q_sample(rays, t, noise)
        pred = self.ray_predictor(self._trunk_input(feats, x_t, ndc), t, valid)
        target = noise if self.config["prediction"] == "eps" else rays
        err = (pred.to(rays.dtype) - target) ** 2
        return {"loss": _masked_mean(err, valid), "t": t}

    def _rt_loss(self, out: Tensor, batch: dict, valid: Tensor | None) -> dict[str, Tensor]:
        out = out.to(torch.promote_types(out.dtype, torch.float32))  # fp32 under autocast
        R_gt, t_gt, K_gt = (batch[k].to(out.dtype) for k in ("R", "t", "K"))
        boxes = batch["crop_boxes"].to(out.dtype)
        f_gt = K_gt[..., 0, 0] / ((boxes[..., 2] - boxes[..., 0]) / 2)
        R = rotation_6d_to_matrix(out[..., :6])
        lr = _masked_mean(((R - R_gt) ** 2).sum((-2, -1)), valid)
        lt = _masked_mean(((out[..., 6:9] - t_gt) ** 2).sum(-1), valid)
        lf = _masked_mean((out[..., 9] - f_gt.log()) ** 2, valid)
        return {"loss": lr + lt + lf, "loss_R": lr, "loss_t": lt, "loss_f": lf}

    # ------------------------------------------------------------------------------------------
    # inference

    @torch.no_grad()
    def sample(self, ndc: Tensor, images: Tensor | None = None, features: Tensor | None = None,
               samples: int = 1, method: str = "diffusion", steps: int | None = None,
               stop_t: int | None = None, generator: torch.Generator | None = None,
               guide: Guide | None = None) -> Tensor:
        """Rays (samples, N, g*g, 6) for ONE scene, in the model's ray frame (see ``to_internal_rays``).

        ndc (N, g*g, 2); images (N, 3, S, S) or features (N, g*g, C) (computed once here otherwise).
        method "diffusion": deterministic DDPM (``steps`` None) or DDIM with ``steps`` steps, returning
        the x0 prediction at ``stop_t`` (config default 29); "regression": one call at t = T-1.
        x_T ~ N(0, I) per sample from ``generator``; samples are batched. Any N >= 1 (mini-batches
        above max_images, see ``denoise_minibatched``). ``guide(x0, t) -> x0`` (model-frame rays
        (samples, N, g*g, 6)), e.g. ``rayinit.guidance.RayGuide``, is applied to every x0 prediction and
        sampling continues from its output (the regression step included).
        """
        if self.mode == "rt":
            raise ValueError("an 'rt' model predicts cameras directly: use predict_rt")
        if method not in ("diffusion", "regression"):
            raise ValueError(f"method must be 'diffusion' or 'regression', got {method!r}")
        if self.mode == "regression" and method == "diffusion":
            raise ValueError("this is a ray-regression model: use method='regression'")
        if samples < 1:
            raise ValueError(f"samples must be >= 1, got {samples}")
        if features is None:
            if images is None:
                raise ValueError("pass images or features")
            features = self.features(images.unsqueeze(0).to(self.device))[0]
        N, P = features.shape[:2]
        feats = features.unsqueeze(0).expand(samples, -1, -1, -1)
        ndc_b = ndc.to(feats).unsqueeze(0).expand(samples, -1, -1, -1)
        x_T = torch.randn((samples, N, P, 6), generator=generator).to(feats)

        def denoise(x: Tensor, t: int) -> Tensor:
            return self.denoise_minibatched(feats, x, ndc_b, t, generator)

        if method == "regression":
            return predict_x0(denoise, x_T, self.T - 1, guide)
        stop = self.config["diffusion"]["stop_t"] if stop_t is None else stop_t
        if steps is None:
            return ddpm_sample(denoise, x_T, self.noise_scheduler, stop, guide=guide)
        return ddim_sample(denoise, x_T, self.noise_scheduler, steps, stop, guide=guide)

    @torch.no_grad()
    def predict_rt(self, ndc: Tensor, crop_boxes: Tensor, images: Tensor | None = None,
                   features: Tensor | None = None, generator: torch.Generator | None = None
                   ) -> tuple[Tensor, Tensor, Tensor]:
        """R+T baseline for one scene -> R (N, 3, 3), t (N, 3), K (N, 3, 3) in original-image pixels.

        K: fx = fy = f * side / 2 (f predicted in half-crop units), principal point at the crop centre.
        For N > max_images the mini-batch scheme is used (image 0's outputs averaged).
        """
        if self.mode != "rt":
            raise ValueError("predict_rt needs an 'rt' model")
        if features is None:
            features = self.features(images.unsqueeze(0).to(self.device))[0]
        feats, ndc = features.unsqueeze(0), ndc.to(features).unsqueeze(0)
        N = feats.shape[1]
        if N <= self.max_images:
            out = self.rt_forward(feats, ndc)[0]
        else:
            perm = torch.randperm(N - 1, generator=generator) + 1
            groups = torch.split(perm, self.max_images - 1)
            out = torch.zeros(N, 10, device=feats.device)
            for g in groups:
                idx = torch.cat([torch.zeros(1, dtype=torch.long), g]).to(feats.device)
                o = self.rt_forward(feats[:, idx], ndc[:, idx])[0]
                out[idx[1:]] = o[1:]
                out[0] += o[0] / len(groups)
        boxes = crop_boxes.to(out)
        R = rotation_6d_to_matrix(out[:, :6])
        half = (boxes[:, 2] - boxes[:, 0]) / 2
        K = torch.zeros(N, 3, 3, dtype=out.dtype, device=out.device)
        K[:, 0, 0] = K[:, 1, 1] = out[:, 9].exp() * half
        K[:, 0, 2], K[:, 1, 2] = (boxes[:, 0] + boxes[:, 2]) / 2, (boxes[:, 1] + boxes[:, 3]) / 2
        K[:, 2, 2] = 1
        return R, out[:, 6:9], K

    def from_internal_rays(self, rays: Tensor) -> Tensor:
        """Rays in the internal world frame (..., 6) -> the model's frame (the inverse of
        ``to_internal_rays``; diag(-1, -1, 1) is its own inverse)."""
        return self.to_internal_rays(rays)

    def to_internal_rays(self, rays: Tensor) -> Tensor:
        """Rays in the model's frame (..., 6) -> the internal world frame (camera 0 ~ R = I, OpenCV).

        Reference checkpoints predict in PyTorch3D's normalised world (camera 0 R_p3d = I): rotating
        directions and moments by diag(-1, -1, 1) gives rayinit's (see reference.py)."""
        if self.config["ray_frame"] == "internal":
            return rays
        Q = PYTORCH3D_TO_INTERNAL_WORLD.to(rays)
        return torch.cat([rays[..., :3] @ Q.T, rays[..., 3:] @ Q.T], dim=-1)


def count_parameters(model: nn.Module) -> dict[str, int]:
    """Parameter counts: total and per top-level module."""
    out = {name: sum(p.numel() for p in m.parameters()) for name, m in model.named_children()}
    out["total"] = sum(p.numel() for p in model.parameters())
    return out


def build_model(config: dict | str | Path, dinov2_weights: str | Path | None = None) -> RayModel:
    """A fresh model to train. A DINOv2 backbone needs its weights file: ``dinov2_weights``, else the
    config's backbone ``weights``, else $RAYINIT_DINOV2_WEIGHTS (FileNotFoundError if none); an
    EfficientNet-Lite0 backbone reads the installed wheel's ImageNet weights."""
    model = RayModel(config)
    if isinstance(model.feature_extractor, EfficientNetBackbone):
        model.feature_extractor.load_weights()
    if isinstance(model.feature_extractor, DinoV2):
        path = dinov2_weights or model.config["backbone"].get("weights") or os.environ.get(DINOV2_ENV)
        if not path:
            raise FileNotFoundError(
                "the DINOv2 backbone needs a local ViT-S/14 weights file (dinov2_vits14_pretrain.pth, a timm "
                "vit_small_patch14_dinov2 .safetensors or a reference co3d checkpoint): pass dinov2_weights, "
                f"set backbone.weights in the config or ${DINOV2_ENV}"
            )
        model.feature_extractor.load_weights(path)
    return model


# ----------------------------------------------------------------------------------------------
# checkpoints


def save_model(model: RayModel, path: str | Path, training: dict | None = None) -> tuple[Path, Path]:
    """Write ``path.safetensors`` (the full state dict) and ``path.json`` ({"config", "training"})."""
    from safetensors.torch import save_file

    stem = strip_suffix(path)
    stem.parent.mkdir(parents=True, exist_ok=True)
    sd = {k: v.detach().cpu().contiguous().clone() for k, v in model.state_dict().items()}
    weights, meta = stem.with_name(stem.name + ".safetensors"), stem.with_name(stem.name + ".json")
    save_file(sd, str(weights), metadata={"format": "rayinit-raymodel", "version": "1"})
    info = {"format": "rayinit-raymodel", "version": 1, "config": model.config, "training": training or {}}
    meta.write_text(json.dumps(info, indent=2, sort_keys=True) + "\n")
    return weights, meta


def load_state_dict_strict(model: RayModel, sd: dict[str, Tensor], source: str) -> None:
    """Load with every key used and every shape equal; ValueError naming the offending keys."""
    own = model.state_dict()
    fe = model.feature_extractor
    pos_key = "feature_extractor.model.pos_embed"
    if isinstance(fe, DinoV2) and pos_key in sd and sd[pos_key].shape != own[pos_key].shape:
        if sd[pos_key].ndim != 3 or sd[pos_key].shape[-1] != own[pos_key].shape[-1]:
            raise ValueError(f"{source}: shape mismatch for {pos_key}: {tuple(sd[pos_key].shape)}")
        fe.model.pos_embed = nn.Parameter(torch.zeros_like(sd[pos_key], dtype=torch.float32))
        fe.requires_grad_(False)
        own = model.state_dict()
    missing = sorted(set(own) - set(sd))
    unexpected = sorted(set(sd) - set(own))
    shapes = sorted(f"{k}: file {tuple(sd[k].shape)} vs model {tuple(own[k].shape)}"
                    for k in set(sd) & set(own) if sd[k].shape != own[k].shape)
    if missing or unexpected or shapes:
        parts = [f"{source} does not match the model config {model.config['name']!r}:"]
        groups = (("missing keys", missing), ("unexpected keys", unexpected), ("shape mismatches", shapes))
        for label, items in groups:
            if items:
                shown = ", ".join(items[:12]) + (f", ... ({len(items)} in all)" if len(items) > 12 else "")
                parts.append(f"{label}: {shown}")
        raise ValueError("; ".join(parts))
    model.load_state_dict(sd, strict=True)


# ----------------------------------------------------------------------------------------------
# inference API


def _as_rgb(image, index: int) -> np.ndarray:
    """One input image -> (H, W, 3) float32 values 0..255."""
    if isinstance(image, (str, Path)):
        from PIL import Image

        path = Path(image)
        if not path.is_file():
            raise FileNotFoundError(f"image {index} not found: {path}")
        with Image.open(path) as im:
            image = np.asarray(im.convert("RGB"))
    elif hasattr(image, "convert") and hasattr(image, "size"):  # PIL image
        image = np.asarray(image.convert("RGB"))
    elif isinstance(image, Tensor):
        image = image.detach().cpu().numpy()
    if not isinstance(image, np.ndarray):
        kind = type(image).__name__
        raise ValueError(f"image {index}: expected a path, PIL image or (H, W, 3) array, got {kind}")
    if image.ndim != 3 or image.shape[2] != 3 or min(image.shape[:2]) < 2:
        raise ValueError(f"image {index}: expected shape (H, W, 3), got {image.shape}")
    if image.dtype == np.uint8:
        return image.astype(np.float32)
    if not np.issubdtype(image.dtype, np.floating):
        raise ValueError(f"image {index}: dtype must be uint8 (0..255) or float (0..1), got {image.dtype}")
    if not np.isfinite(image).all():
        raise ValueError(f"image {index} contains NaN or Inf")
    if image.min() < 0 or image.max() > 1:
        lo, hi = float(image.min()), float(image.max())
        raise ValueError(f"image {index}: float images must lie in [0, 1], got [{lo}, {hi}]")
    return image.astype(np.float32) * 255.0


def _check_box(box, index: int, size: tuple[int, int]) -> np.ndarray | None:
    if box is None:
        return None
    b = np.asarray(box, dtype=np.float64)
    if b.shape != (4,) or not np.isfinite(b).all():
        raise ValueError(f"box {index}: expected 4 finite numbers [x0, y0, x1, y1], got {box!r}")
    if b[2] <= b[0] or b[3] <= b[1]:
        raise ValueError(f"box {index}: needs x1 > x0 and y1 > y0, got {b.tolist()}")
    W, H = size
    if b[2] <= 0 or b[3] <= 0 or b[0] >= W or b[1] >= H:
        raise ValueError(f"box {index} {b.tolist()} lies outside its {W} x {H} image")
    return b


def prepare_inputs(images, boxes=None, image_size: int = 224, grid: int = 16) -> dict[str, Tensor]:
    """Images (paths, PIL, (H, W, 3) uint8 / float 0..1 arrays) and optional object boxes
    [x0, y0, x1, y1] in their pixels -> crops (N, 3, S, S) in [-1, 1], crop_boxes (N, 4) float64
    (square, x1.15 around the box, or the centre square), image_sizes (N, 2) (W, H), ndc (N, g*g, 2)."""
    from rayinit import geometry
    from rayinit.data.crops import CropConfig, choose_box, crop_image, normalize_image

    if isinstance(images, (str, Path, np.ndarray, Tensor)) or not hasattr(images, "__len__"):
        raise ValueError("images must be a sequence of images (paths, PIL images or arrays)")
    if len(images) < 2:
        raise ValueError(f"need at least 2 images, got {len(images)}")
    if boxes is not None and len(boxes) != len(images):
        raise ValueError(f"got {len(boxes)} boxes for {len(images)} images")
    crop_cfg = CropConfig(size=image_size)
    crops, crop_boxes, sizes = [], [], []
    for i, image in enumerate(images):
        rgb = _as_rgb(image, i)
        size = (rgb.shape[1], rgb.shape[0])
        box = choose_box(size, _check_box(None if boxes is None else boxes[i], i, size), config=crop_cfg)
        crops.append(torch.from_numpy(normalize_image(crop_image(rgb, box, image_size))).permute(2, 0, 1))
        crop_boxes.append(box)
        sizes.append(size)
    crop_boxes_t = torch.tensor(np.stack(crop_boxes), dtype=torch.float64)
    sizes_t = torch.tensor(sizes, dtype=torch.float64)
    return {"images": torch.stack(crops), "crop_boxes": crop_boxes_t, "image_sizes": sizes_t,
            "ndc": geometry.ndc_coordinates(crop_boxes_t, sizes_t, grid)}


INTRINSICS = ("centred", "free")  # rays -> cameras: principal point at the image centre, or a free homography


def rays_to_prediction(rays: Tensor, crop_boxes: Tensor, grid: int, robust: bool = True,
                       image_sizes: Tensor | None = None, intrinsics: str = "centred") -> dict:
    """Internal-frame rays (N, g*g, 6) -> {"R", "t", "K", "score"} (float64 numpy).

    ``intrinsics`` "centred" (needs ``image_sizes`` (N, 2) as (W, H)): ``geometry.rays_to_cameras_centred``
    (principal point at the image centre, focal by search; IRLS with ``robust``), far less sensitive to
    ray noise than a free homography. "free": ``geometry.rays_to_cameras_robust`` (IRLS) or
    ``rays_to_cameras`` (the paper's DLT + RQ). K is in pixels of the original images since the crop
    boxes are. Score: the mean norm of the difference between the (unit-direction, projected) rays and
    the rays of the recovered pinhole cameras, i.e. how well one pinhole camera per image explains the
    predicted bundle; lower is better.
    """
    if intrinsics not in INTRINSICS:
        raise ValueError(f"intrinsics must be one of {INTRINSICS}, got {intrinsics!r}")
    if intrinsics == "centred" and image_sizes is None:
        raise ValueError("intrinsics 'centred' needs the image sizes (image_sizes)")
    from rayinit import geometry

    rays, boxes = project_rays(rays.double().cpu()), crop_boxes.double().cpu()
    if intrinsics == "centred":
        R, t, K = geometry.rays_to_cameras_centred(rays, boxes, torch.as_tensor(image_sizes).cpu(), grid,
                                                   iters=3 if robust else 0)
    else:
        fit = geometry.rays_to_cameras_robust if robust else geometry.rays_to_cameras
        R, t, K = fit(rays, boxes, grid)
    score = (geometry.cameras_to_rays(R, t, K, boxes, grid) - rays).norm(dim=-1).mean()
    return {"R": R.numpy(), "t": t.numpy(), "K": K.numpy(), "score": float(score), "rays": rays.numpy()}
