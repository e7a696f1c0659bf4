"""The dense SIFT backbone: shapes, determinism, agreement with OpenCV's SIFT, locality, no parameters,
training the transformer on its features, checkpoints, the feature cache."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from rayinit import geometry
from rayinit.models import (
    DenseSift,
    RayModel,
    build_model,
    count_parameters,
    load_model,
    resolve_config,
    save_model,
)
from rayinit.models.backbones import build_backbone
from rayinit.models.feature_cache import FeatureCache

torch.set_num_threads(1)


def textures(n: int, size: int, seed: int = 0, detail: int = 12) -> torch.Tensor:
    """n smooth random RGB images (n, 3, size, size) in [-1, 1]."""
    gen = torch.Generator().manual_seed(seed)
    x = torch.rand(n, 3, detail, detail, generator=gen)
    return F.interpolate(x, size=size, mode="bicubic", align_corners=False).clamp(0, 1) * 2 - 1


def sift_config(mode: str = "diffusion", **backbone) -> dict:
    return {"name": f"tiny_sift_{mode}", "mode": mode, "image_size": 64, "grid": 4,
            "backbone": {"name": "sift", "scales": [1, 2], **backbone},
            "transformer": {"hidden": 64, "depth": 2, "heads": 4, "mlp_ratio": 2.0, "max_images": 8}}


def test_shapes_dims_and_no_parameters():
    images = textures(2, 112)
    backbone = DenseSift(8)
    f = backbone(images)
    assert f.shape == (2, 3 * 128 + 6, 8, 8) and backbone.feature_dim == 390 and backbone.frozen
    assert DenseSift(5, scales=[1.5])(textures(1, 100)).shape == (1, 134, 5, 5)  # any size and grid
    assert not list(backbone.parameters()) and not backbone.state_dict()
    desc = f[:, :384].reshape(2, 3, 128, 8, 8)
    assert (desc >= 0).all()
    assert torch.allclose(desc.norm(dim=2), torch.full((2, 3, 8, 8), math.sqrt(128)), rtol=1e-5)
    assert torch.allclose(f[:, 384:387], F.adaptive_avg_pool2d(images, 8), atol=1e-6)
    flat = DenseSift(4)(torch.full((1, 3, 64, 64), 0.2))
    assert torch.all(flat[:, :384] == 0) and torch.allclose(flat[:, 384:387], torch.tensor(0.2))
    assert torch.allclose(flat[:, 387:], torch.tensor(0.0), atol=1e-3)

    model = RayModel("cpu_sift")
    cfg = model.config
    assert (cfg["image_size"], cfg["grid"], cfg["transformer"]["hidden"]) == (112, 8, 128)
    assert (cfg["transformer"]["depth"], cfg["transformer"]["heads"]) == (4, 4)
    assert model.feature_dim == 390 and model.ray_predictor.x_embedder.proj.in_channels == 390 + 8
    assert count_parameters(model)["feature_extractor"] == 0
    assert model.features(textures(6, 112).reshape(2, 3, 3, 112, 112)).shape == (2, 3, 64, 390)


def test_deterministic_and_batch_independent():
    images = textures(4, 112, seed=1)
    backbone = DenseSift(8)
    a, b = backbone(images), backbone(images)
    assert torch.equal(a, b)
    alone = torch.cat([backbone(im[None]) for im in images])
    assert torch.allclose(a, alone, atol=1e-5)


def test_matches_opencv_sift():
    """Same keypoints (cell centres, upright, OpenCV size = window / 6), RootSIFT applied to OpenCV's."""
    S, g, scales = 112, 8, (1, 2, 4)
    rgb = ((textures(3, S, seed=2).permute(0, 2, 3, 1).numpy() + 1) * 127.5).round().astype(np.uint8)
    images = torch.from_numpy(rgb).permute(0, 3, 1, 2).float() / 127.5 - 1
    ours = DenseSift(g, scales)(images)[:, :384].reshape(3, 3, 128, g * g).permute(0, 1, 3, 2)
    c = S / g
    kps = [cv2.KeyPoint((j + 0.5) * c - 0.5, (i + 0.5) * c - 0.5, k * c / 6)
           for k in scales for i in range(g) for j in range(g)]
    sift = cv2.SIFT_create()
    ref = []
    for im in rgb:
        out_kps, d = sift.compute(cv2.cvtColor(im, cv2.COLOR_RGB2GRAY), kps)
        assert len(out_kps) == len(kps)
        ref.append(np.sqrt(d / d.sum(1, keepdims=True)).reshape(3, g * g, 128) * math.sqrt(128))
    ref = torch.from_numpy(np.stack(ref))
    same = F.cosine_similarity(ours, ref, dim=-1)
    other = F.cosine_similarity(ours, ref.roll(1, dims=2), dim=-1)  # a neighbouring cell's
    for k in range(len(scales)):
        assert same[:, k].mean() > 0.97 and same[:, k].min() > 0.9
        assert same[:, k].mean() > other[:, k].mean() + 0.05


def test_translation_moves_the_features():
    """Descriptors are local: shifting the image by one cell shifts the features by one cell (cells
    whose windows stay inside the image and off the wrapped-in band), and changes them in place."""
    S, g = 224, 16
    images = textures(1, S, seed=3, detail=24)
    shifted = images.roll((S // g, S // g), dims=(2, 3))
    backbone = DenseSift(g)
    f, fs = backbone(images), backbone(shifted)
    assert torch.allclose(fs[..., 4:13, 4:13], f[..., 3:12, 3:12], atol=1e-4)
    assert (fs[..., 4:13, 4:13] - f[..., 4:13, 4:13]).abs().amax() > 1


def test_config_entries_checked():
    cfg = resolve_config(sift_config())
    assert cfg["backbone"] == {"name": "sift", "scales": [1, 2], "grid": 4}
    with pytest.raises(ValueError, match=r"unknown entries \['feature_dim'\]"):
        resolve_config(sift_config(feature_dim=390))
    for bad in ([], [0, 1], "124", [1, float("nan")]):
        with pytest.raises(ValueError, match="scales"):
            RayModel(sift_config(scales=bad))
    with pytest.raises(ValueError, match="cache_size"):
        RayModel(sift_config(cache_size="all"))
    assert build_backbone({"name": "sift", "grid": 8}).scales == (1.0, 2.0, 4.0)
    with pytest.raises(ValueError, match="'sift'"):
        build_backbone({"name": "surf", "grid": 8})


def test_training_changes_only_the_transformer():
    torch.manual_seed(0)
    model = build_model(sift_config())
    before = {k: v.clone() for k, v in model.state_dict().items()}
    assert not any(k.startswith("feature_extractor.") for k in before)
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-3)
    batch = scene_pair()
    gen = torch.Generator().manual_seed(0)
    model.train()
    for _ in range(3):
        loss = model(batch, generator=gen)["loss"]
        assert torch.isfinite(loss)
        opt.zero_grad()
        loss.backward()
        opt.step()
    changed = {k for k, v in model.state_dict().items() if not torch.equal(v, before[k])}
    assert changed and all(k.startswith("ray_predictor.") for k in changed)


def test_save_load_round_trip(tmp_path):
    torch.manual_seed(1)
    model = RayModel(sift_config()).eval()
    for p in model.ray_predictor.parameters():
        p.data.add_(0.3 * torch.randn_like(p))
    weights, _ = save_model(model, tmp_path / "m")
    from safetensors.torch import load_file

    assert not any(k.startswith("feature_extractor.") for k in load_file(str(weights)))
    loaded = load_model(tmp_path / "m")
    assert loaded.config == model.config and isinstance(loaded.feature_extractor, DenseSift)
    batch = scene_pair()
    kw = {"images": batch["images"][0], "steps": 3}
    a = model.sample(batch["ndc"][0], generator=torch.Generator().manual_seed(0), **kw)
    b = loaded.sample(batch["ndc"][0], generator=torch.Generator().manual_seed(0), **kw)
    assert torch.equal(a, b)


def test_feature_cache():
    calls: list[int] = []

    def compute(x: torch.Tensor) -> torch.Tensor:
        calls.append(len(x))
        return x.flatten(1)[:, :2] * 2

    images = textures(5, 8, seed=4)
    cache = FeatureCache(3)
    assert torch.equal(cache(images[:3], compute), compute(images[:3]))
    calls.clear()
    out = cache(images[[0, 3, 3]], compute)  # full: a hit on the oldest entry and a repeated new image
    assert calls == [1] and torch.equal(out, compute(images[[0, 3, 3]])) and len(cache) == 3
    calls.clear()
    cache(images[[0, 3, 2]], compute)  # 1 was evicted (least recently used), 0, 2, 3 are kept
    assert calls == [] and len(cache) == 3
    cache(images[[4, 1, 2, 0]], compute)  # more images than the cache holds
    assert calls == [2] and len(cache) == 3
    backbone = DenseSift(4, cache_size=8)
    plain = DenseSift(4)(images.repeat(1, 1, 8, 8))
    assert torch.equal(backbone(images.repeat(1, 1, 8, 8)), plain) and len(backbone.cache) == 5
    assert torch.equal(backbone(images.repeat(1, 1, 8, 8)[[4, 2]]), plain[[4, 2]])


# ----------------------------------------------------------------------------------------------
# learning from the features


def look_at(centres: torch.Tensor) -> torch.Tensor:
    """World-to-camera OpenCV rotations whose optical axes point at the origin, y roughly down."""
    z = F.normalize(-centres, dim=-1)
    x = F.normalize(torch.linalg.cross(torch.tensor([0.0, 1.0, 0.0], dtype=z.dtype).expand_as(z), z), dim=-1)
    return torch.stack([x, torch.linalg.cross(z, x), z], dim=-2)


def scene_pair(n: int = 3, grid: int = 4, size: int = 64) -> dict:
    """A batch of two scenes of n views whose crops and NDC grids are the same and whose cameras and
    images differ: only the image features tell them apart."""
    boxes = torch.tensor([[40.0, 20.0, 200.0, 180.0]] * n, dtype=torch.float64)
    sizes = torch.tensor([[240.0, 200.0]] * n, dtype=torch.float64)
    K = torch.tensor([[250.0, 0, 120], [0, 250, 100], [0, 0, 1]], dtype=torch.float64).expand(n, 3, 3)
    rays = []
    for seed in (0, 1):
        gen = torch.Generator().manual_seed(seed)
        c = F.normalize(torch.randn(n, 3, generator=gen, dtype=torch.float64), dim=-1) * 3
        R = look_at(c)
        Rn, tn, _ = geometry.normalize_scene(R, -(R @ c[..., None])[..., 0])
        rays.append(geometry.cameras_to_rays(Rn, tn, K, boxes, grid).float())
    ndc = geometry.ndc_coordinates(boxes, sizes, grid).float()
    return {"images": textures(2 * n, size, seed=5).reshape(2, n, 3, size, size),
            "rays": torch.stack(rays), "ndc": ndc.expand(2, n, grid * grid, 2).clone()}


def test_regression_learns_from_the_features_quickly():
    """Two scenes that differ only in their images: a model blind to them cannot beat predicting the
    mean of their rays; on the SIFT features a tiny regression model gets well below that in 100 steps
    (to about 1 % of it; below a quarter of it after about 50 steps)."""
    torch.manual_seed(0)
    batch = scene_pair()
    floor = float(((batch["rays"][0] - batch["rays"][1]) ** 2).mean() / 4)
    model = RayModel(sift_config("regression")).train()
    opt = torch.optim.Adam(model.parameters(), lr=2e-3)
    gen = torch.Generator().manual_seed(0)
    losses = []
    for _ in range(100):
        loss = model(batch, generator=gen)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert np.mean(losses[-10:]) < 0.25 * floor, (floor, losses[::15])
