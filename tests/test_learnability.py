"""The model learns: a tiny ray-diffusion model fitted to one fixed batch of rendered scenes drives its
loss down and its rotation accuracy on that batch up (the full check, 16 scenes with every view subset,
is ``rayinit train --config learnability``: BENCHMARKS.md)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

pytest.importorskip("open3d")

from rayinit import validation  # noqa: E402
from rayinit.data.collate import pad_collate  # noqa: E402
from rayinit.metrics import evaluate_cameras  # noqa: E402
from rayinit.models import build_model, rays_to_prediction  # noqa: E402

TINY = {"name": "tiny", "mode": "diffusion", "image_size": 64, "grid": 4,
        "backbone": {"name": "sift", "scales": [1, 2]},
        "transformer": {"hidden": 64, "depth": 2, "heads": 4, "mlp_ratio": 2.0, "max_images": 8}}


def _accuracy(model, samples: list[dict]) -> float:
    """Mean rot@15 of DDIM (5 steps) predictions; rays that admit no camera score 0."""
    model.eval()
    scores = []
    for s in samples:
        rays = model.sample(s["ndc"], images=s["images"], steps=5, generator=torch.Generator().manual_seed(0))
        try:
            p = rays_to_prediction(rays[0], s["crop_boxes"], model.grid, image_sizes=s["image_sizes"])
        except ValueError:
            scores.append(0.0)
            continue
        scores.append(evaluate_cameras(p["R"], p["t"], s["R"].double(), s["t"].double())["rot@15"])
    model.train()
    return float(np.mean(scores))


def test_a_fixed_batch_is_learnt():
    conf = validation.resolve_conf({"scenes": 2, "seed": 0, "views": 4, "n_views": [4], "render_size": 96,
                                  "draws": 2})
    scenes = validation.load_scenes(conf)
    samples = [validation.draw_sample(scenes[k], 4, d, conf, 64, 4, k) for k in range(2) for d in range(2)]
    batch = pad_collate(samples)
    torch.manual_seed(0)
    model = build_model(TINY)
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], 2e-3)
    gen = torch.Generator().manual_seed(0)
    before = _accuracy(model, samples)
    losses = []
    for _ in range(150):
        loss = model(batch, generator=gen)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert np.mean(losses[-20:]) < 0.05 * np.mean(losses[:5]), (losses[:5], losses[-20:])
    after = _accuracy(model, samples)
    assert before <= 0.25 and after >= 0.9, (before, after)
