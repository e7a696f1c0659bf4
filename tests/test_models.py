"""The ray models: shapes, adaLN-Zero init, overfitting one scene, the samplers, checkpoints, DINOv2."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from rayinit import geometry
from rayinit.models import (
    DinoV2,
    RayDiT,
    RayModel,
    count_parameters,
    files,
    load_dinov2_state_dict,
    load_model,
    predict_cameras,
    prepare_inputs,
    resolve_config,
    save_model,
)
from rayinit.models.backbones import _DinoViT
from rayinit.models.diffusion import NoiseScheduler, ddim_timesteps, project_rays
from rayinit.models.dit import TimestepEmbedder, sinusoid_table
from rayinit.models.raymodel import rays_to_prediction, rotation_6d_to_matrix

torch.set_num_threads(2)


def tiny_config(mode: str = "diffusion", grid: int = 4, max_images: int = 8, **transformer) -> dict:
    tc = {"hidden": 32, "depth": 2, "heads": 2, "mlp_ratio": 2.0, "max_images": max_images, **transformer}
    return {"name": f"tiny_{mode}", "mode": mode, "image_size": 64, "grid": grid,
            "backbone": {"name": "cnn", "feature_dim": 32, "channels": [8, 16, 16]}, "transformer": tc}


def look_at(centres: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """World-to-camera OpenCV rotations whose optical axes point at the origin, random roll."""
    z = torch.nn.functional.normalize(-centres, dim=-1)
    tmp = torch.randn(centres.shape, generator=gen, dtype=centres.dtype)
    x = torch.nn.functional.normalize(torch.linalg.cross(tmp, z, dim=-1), dim=-1)
    y = torch.linalg.cross(z, x, dim=-1)
    return torch.stack([x, y, z], dim=-2)


def make_scene(n: int, grid: int, seed: int = 0, size: tuple[int, int] = (320, 240)) -> dict:
    """One normalised synthetic scene (float64): cameras around the origin, rays, ndc, crop boxes."""
    gen = torch.Generator().manual_seed(seed)
    c = torch.nn.functional.normalize(torch.randn(n, 3, generator=gen, dtype=torch.float64), dim=-1)
    c = c * (2.5 + torch.rand(n, 1, generator=gen, dtype=torch.float64))
    R = look_at(c, gen)
    t = -(R @ c[..., None])[..., 0]
    W, H = size
    f = 300 * (1 + 0.1 * torch.rand(n, generator=gen, dtype=torch.float64))
    K = torch.zeros(n, 3, 3, dtype=torch.float64)
    K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2], K[:, 2, 2] = f, f, W / 2, H / 2, 1
    centre = torch.tensor([W / 2, H / 2], dtype=torch.float64) + 20 * (torch.rand(n, 2, generator=gen) - 0.5)
    half = 90 + 20 * torch.rand(n, 1, generator=gen, dtype=torch.float64)
    boxes = torch.cat([centre - half, centre + half], dim=-1)
    Rn, tn, _ = geometry.normalize_scene(R, t)
    sizes = torch.tensor([[W, H]] * n, dtype=torch.float64)
    return {"R": Rn, "t": tn, "K": K, "crop_boxes": boxes, "image_sizes": sizes,
            "rays": geometry.cameras_to_rays(Rn, tn, K, boxes, grid),
            "ndc": geometry.ndc_coordinates(boxes, sizes, grid),
            "images": torch.rand(n, 3, 64, 64, generator=gen) * 2 - 1}


def rotation_angles_deg(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    """Angles between relative rotations R_i R_0^T of two camera sets (world-frame invariant)."""
    rel_a = Ra @ Ra[0].T
    rel_b = Rb @ Rb[0].T
    cos = (np.trace(rel_a @ np.transpose(rel_b, (0, 2, 1)), axis1=1, axis2=2) - 1) / 2
    return np.degrees(np.arccos(np.clip(cos, -1, 1)))


def batch_of(scene: dict) -> dict:
    return {k: (v.float() if v.is_floating_point() else v).unsqueeze(0) for k, v in scene.items()}


# ----------------------------------------------------------------------------------------------
# transformer


def test_sinusoid_tables_and_timestep_embedding():
    table = sinusoid_table(5, 6, 70007.0)[0].double()
    for pos in range(5):
        for j in range(6):
            angle = pos / 70007.0 ** (2 * (j // 2) / 6)
            want = math.sin(angle) if j % 2 == 0 else math.cos(angle)
            assert table[pos, j].item() == pytest.approx(want, abs=1e-6)
    emb = TimestepEmbedder(8, freq_dim=4)
    captured = {}
    emb.mlp[0].register_forward_pre_hook(lambda m, i: captured.update(x=i[0]))
    emb(torch.tensor([3.0]))
    freqs = [1.0, math.exp(-math.log(10000.0) / 2)]
    want = [math.cos(3 * f) for f in freqs] + [math.sin(3 * f) for f in freqs]  # cos half first
    assert torch.allclose(captured["x"][0], torch.tensor(want), atol=1e-6)


def test_adaln_zero_initialisation():
    torch.manual_seed(0)
    net = RayDiT(in_channels=40, grid=4, hidden=32, depth=3, heads=2)
    x = torch.randn(2, 3, 16, 40)
    h = net.x_pos_enc(net.x_embedder(x.permute(0, 1, 3, 2).reshape(6, 40, 4, 4)).flatten(2).transpose(1, 2)
                      .reshape(2, 3, 16, 32))
    c = net.t_embedder(torch.tensor([5, 70]))
    for block in net.blocks:
        mods = block.adaLN_modulation(c)
        assert torch.count_nonzero(mods) == 0  # shifts, scales and gates are all zero
        assert torch.equal(block(h, c), h)  # both residual branches contribute exactly zero
    assert torch.count_nonzero(net(x, torch.tensor([5, 70]))) == 0
    assert net.t_embedder.mlp[0].weight.std().item() == pytest.approx(0.02, rel=0.2)


def test_shapes_and_minibatching(monkeypatch):
    torch.manual_seed(0)
    model = RayModel(tiny_config()).eval()
    for n in (2, 3, 8, 11):
        scene = make_scene(n, grid=4, seed=n)
        if n <= 8:
            loss = model(batch_of(scene), generator=torch.Generator().manual_seed(0))["loss"]
            assert loss.ndim == 0 and torch.isfinite(loss)
        calls = []
        real = model.denoise

        def spy(feats, x_t, ndc, t, valid=None, calls=calls, real=real):
            calls.append(feats.shape[1])
            return real(feats, x_t, ndc, t, valid)

        monkeypatch.setattr(model, "denoise", spy)
        out = model.sample(scene["ndc"].float(), images=scene["images"], samples=2, steps=3,
                           generator=torch.Generator().manual_seed(1))
        monkeypatch.undo()
        assert out.shape == (2, n, 16, 6) and torch.isfinite(out).all()
        per_step = 1 if n <= 8 else math.ceil((n - 1) / 7)
        assert len(calls) == 3 * per_step and max(calls) <= 8
    with pytest.raises(ValueError, match="max_images"):
        model.ray_predictor(torch.zeros(1, 9, 16, 40), torch.tensor([0]))


def test_minibatch_averages_image_zero(monkeypatch):
    model = RayModel(tiny_config(max_images=3)).eval()
    seen = []

    def fake(feats, x_t, ndc, t, valid=None):
        seen.append(feats[0, :, 0, 0].tolist())
        out = feats[..., :6].clone()
        out[:, 0] = len(seen)  # image 0 gets the call number: the average is the mean of the calls
        return out

    monkeypatch.setattr(model, "denoise", fake)
    feats = torch.arange(6.0).reshape(1, 6, 1, 1).expand(1, 6, 16, 32).contiguous()
    out = model.denoise_minibatched(feats, torch.zeros(1, 6, 16, 6), torch.zeros(1, 6, 16, 2), 5,
                                    torch.Generator().manual_seed(0))
    assert len(seen) == 3 and all(s[0] == 0.0 and len(s) <= 3 for s in seen)
    assert sorted(i for s in seen for i in s[1:]) == [1.0, 2.0, 3.0, 4.0, 5.0]
    assert torch.allclose(out[0, 0], torch.full((16, 6), 2.0))  # (1 + 2 + 3) / 3
    assert torch.equal(out[0, 1:, :, 0], feats[0, 1:, :, 0])


def test_attention_mask_ignores_padded_images():
    torch.manual_seed(0)
    net = RayDiT(in_channels=10, grid=2, hidden=16, depth=2, heads=2)
    for p in net.parameters():
        torch.nn.init.normal_(p, std=0.2)
    x = torch.randn(1, 3, 4, 10)
    valid = torch.tensor([[True, True, False]])
    t = torch.tensor([10])
    a = net(x, t, valid)
    x2 = x.clone()
    x2[:, 2] = torch.randn(4, 10)
    assert torch.allclose(a[:, :2], net(x2, t, valid)[:, :2], atol=1e-5)
    assert torch.allclose(net(x[:, :2], t), a[:, :2], atol=1e-5)


# ----------------------------------------------------------------------------------------------
# diffusion


def test_schedule_and_ddim_timesteps():
    s = NoiseScheduler()
    assert s.betas[0].item() == pytest.approx(1e-4) and s.betas[-1].item() == pytest.approx(0.2)
    assert torch.allclose(s.alphas_cumprod, torch.cumprod(1 - s.betas, 0))
    x0, eps = torch.randn(2, 3, 6), torch.randn(2, 3, 6)
    xt = s.q_sample(x0, torch.tensor([0, 99]), eps)
    a = s.alphas_cumprod[99]
    assert torch.allclose(xt[1], a.sqrt() * x0[1] + (1 - a).sqrt() * eps[1])
    assert torch.allclose(s.x0_from_eps(xt[1], 99, eps[1]), x0[1], atol=1e-3)
    ts = ddim_timesteps(s, 10, 29)
    assert ts[0] == 99 and ts[-1] == 29 and len(ts) == 10 and ts == sorted(ts, reverse=True)
    r = project_rays(torch.randn(5, 6))
    assert torch.allclose(r[:, :3].norm(dim=-1), torch.ones(5))
    assert (r[:, :3] * r[:, 3:]).sum(-1).abs().max() < 1e-6


def perturbed_model(seed: int = 0) -> RayModel:
    torch.manual_seed(seed)
    model = RayModel(tiny_config()).eval()
    for p in model.ray_predictor.parameters():  # leave the zero init so outputs depend on inputs
        p.data.add_(0.3 * torch.randn_like(p))
    return model


def test_sampler_deterministic_by_seed():
    model = perturbed_model()
    scene = make_scene(3, grid=4)
    ndc, images = scene["ndc"].float(), scene["images"]
    for steps in (None, 4):
        def run(seed, steps=steps):
            return model.sample(ndc, images=images, samples=2, steps=steps,
                                generator=torch.Generator().manual_seed(seed))

        a, b, c = run(7), run(7), run(8)
        assert torch.equal(a, b)
        assert not torch.allclose(a, c, atol=1e-4)
        assert not torch.allclose(a[0], a[1], atol=1e-4)  # samples in one call differ too


def test_early_stop_returns_x0_prediction(monkeypatch):
    model = RayModel(tiny_config()).eval()
    ts = []

    def fake(feats, x_t, ndc, t, valid=None):
        ts.append(t)
        return torch.full_like(x_t, float(t))

    monkeypatch.setattr(model, "denoise", fake)
    scene = make_scene(2, grid=4)
    gen = torch.Generator().manual_seed(0)
    out = model.sample(scene["ndc"].float(), images=scene["images"], generator=gen)
    assert ts == list(range(99, 28, -1))  # 71 network calls, x0 returned at t = 29
    assert torch.allclose(out, project_rays(torch.full_like(out, 29.0)))
    ts.clear()
    model.sample(scene["ndc"].float(), images=scene["images"], method="regression")
    assert ts == [99]


def test_features_computed_once_per_sample(monkeypatch):
    model = perturbed_model()
    calls = []
    real = model.feature_extractor.forward
    monkeypatch.setattr(model.feature_extractor, "forward", lambda x: calls.append(len(x)) or real(x))
    scene = make_scene(3, grid=4)
    model.sample(scene["ndc"].float(), images=scene["images"], samples=3)
    assert calls == [3]


# ----------------------------------------------------------------------------------------------
# overfitting one scene


@pytest.mark.parametrize("mode", ["regression", "diffusion"])
def test_overfit_one_scene(mode):
    torch.manual_seed(0)
    scene = make_scene(3, grid=4, seed=3)
    model = RayModel(tiny_config(mode, hidden=64, heads=4))
    batch = batch_of(scene)
    opt = torch.optim.Adam(model.parameters(), lr=2e-3)
    gen = torch.Generator().manual_seed(0)
    model.train()
    for _ in range(200):
        loss = model(batch, generator=gen)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.eval()
    method = "regression" if mode == "regression" else "diffusion"
    rays = model.sample(batch["ndc"][0], images=batch["images"][0], method=method, steps=10,
                        generator=torch.Generator().manual_seed(0))[0]
    assert (rays.double() - scene["rays"]).norm(dim=-1).mean() < 0.05
    pred = rays_to_prediction(rays, scene["crop_boxes"], 4, intrinsics="free")
    assert rotation_angles_deg(pred["R"], scene["R"].numpy()).max() < 5
    assert np.allclose(pred["K"][:, 0, 0], scene["K"][:, 0, 0].numpy(), rtol=0.08)
    assert pred["score"] < 0.05


# ----------------------------------------------------------------------------------------------
# R+T baseline


def test_loss_targets_stay_float32_under_bf16_autocast(monkeypatch):
    """Under autocast (bf16 training on CUDA) the rays, noise and loss stay float32: a network that
    answers 0 gives exactly the mean squared ray, not that of rays rounded to bf16 (~1e-3 off)."""
    model = RayModel(tiny_config())
    batch = batch_of(make_scene(3, grid=4))
    zeros = lambda x, t, valid=None: torch.zeros((*x.shape[:-1], 6), dtype=torch.bfloat16)  # noqa: E731
    monkeypatch.setattr(model.ray_predictor, "forward", zeros)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        loss = model(batch)["loss"]
    assert loss.dtype == torch.float32
    assert torch.allclose(loss, batch["rays"].pow(2).mean(), rtol=1e-6)


def test_rt_baseline_loss_and_cameras():
    torch.manual_seed(0)
    model = RayModel(tiny_config("rt"))
    scene = make_scene(3, grid=4)
    out = model(batch_of(scene))
    assert torch.isfinite(out["loss"]) and set(out) >= {"loss_R", "loss_t", "loss_f"}
    out["loss"].backward()
    R, t, K = model.eval().predict_rt(scene["ndc"].float(), scene["crop_boxes"], images=scene["images"])
    assert torch.allclose(R, torch.eye(3).expand(3, 3, 3), atol=1e-6)  # initial head: identity
    boxes = scene["crop_boxes"].float()
    assert torch.allclose(K[:, 0, 2], (boxes[:, 0] + boxes[:, 2]) / 2)
    assert torch.allclose(K[:, 0, 0], 3 * (boxes[:, 2] - boxes[:, 0]) / 2, rtol=1e-5)
    Q = rotation_6d_to_matrix(torch.randn(10, 6))
    assert torch.allclose(Q @ Q.transpose(1, 2), torch.eye(3).expand(10, 3, 3), atol=1e-5)
    assert torch.allclose(torch.linalg.det(Q), torch.ones(10), atol=1e-5)


# ----------------------------------------------------------------------------------------------
# checkpoints and configs


def test_save_load_round_trip(tmp_path):
    model = perturbed_model(1)
    weights, meta = save_model(model, tmp_path / "m", training={"steps": 3})
    assert weights.name == "m.safetensors" and meta.name == "m.json"
    assert json.loads(meta.read_text())["training"] == {"steps": 3}
    for source in (weights, tmp_path / "m", str(weights)):
        loaded = load_model(source)
        a, b = model.state_dict(), loaded.state_dict()
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    scene = make_scene(2, grid=4)
    kw = {"images": scene["images"], "steps": 3}
    assert torch.equal(model.sample(scene["ndc"].float(), generator=torch.Generator().manual_seed(0), **kw),
                       loaded.sample(scene["ndc"].float(), generator=torch.Generator().manual_seed(0), **kw))


def test_checkpoint_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="weights not found"):
        load_model(tmp_path / "absent.safetensors")
    save_model(perturbed_model(), tmp_path / "m")
    meta = json.loads((tmp_path / "m.json").read_text())
    tc = meta["config"]["transformer"]
    wrong = dict(meta, config=dict(meta["config"], transformer=dict(tc, hidden=48)))
    (tmp_path / "wrong.json").write_text(json.dumps(wrong))
    (tmp_path / "wrong.safetensors").write_bytes((tmp_path / "m.safetensors").read_bytes())
    with pytest.raises(ValueError, match=r"shape mismatches: .*ray_predictor\.blocks\.0\.attn\.qkv\.weight"):
        load_model(tmp_path / "wrong")
    deeper = dict(meta, config=dict(meta["config"], transformer=dict(tc, depth=3)))
    (tmp_path / "deeper.json").write_text(json.dumps(deeper))
    (tmp_path / "deeper.safetensors").write_bytes((tmp_path / "m.safetensors").read_bytes())
    with pytest.raises(ValueError, match=r"missing keys: .*ray_predictor\.blocks\.2\."):
        load_model(tmp_path / "deeper")
    from safetensors.torch import load_file, save_file

    sd = load_file(str(tmp_path / "m.safetensors"))
    sd["extra.weight"] = torch.zeros(2)
    save_file(sd, str(tmp_path / "extra.safetensors"))
    (tmp_path / "extra.json").write_text((tmp_path / "m.json").read_text())
    with pytest.raises(ValueError, match=r"unexpected keys: extra\.weight"):
        load_model(tmp_path / "extra")
    (tmp_path / "nojson.safetensors").write_bytes((tmp_path / "m.safetensors").read_bytes())
    with pytest.raises(FileNotFoundError, match=r"nojson\.json"):
        load_model(tmp_path / "nojson.safetensors")
    with pytest.raises(ValueError, match="unknown model config entry"):
        resolve_config(dict(meta["config"], hiden=3))
    with pytest.raises(ValueError, match="mode"):
        resolve_config(dict(meta["config"], mode="gan"))


def test_missing_model_name_is_clear(monkeypatch, tmp_path):
    with pytest.raises(FileNotFoundError, match=r"no_such_model\.safetensors.*shipped models: default"):
        load_model("no_such_model")
    monkeypatch.setattr(files, "WEIGHTS_DIR", tmp_path)  # where shipped names are looked up
    with pytest.raises(FileNotFoundError, match=r"default\.safetensors.*shipped models: none.*train"):
        load_model("default")


def test_shipped_configs():
    for name in ("cpu", "cpu_regression", "cpu_rt", "paper"):
        cfg = resolve_config(name)
        assert cfg["name"] == name
    paper = resolve_config("paper")
    want = {"hidden": 1152, "depth": 16, "heads": 16, "mlp_ratio": 4.0, "max_images": 8}
    assert paper["transformer"] == want
    assert paper["backbone"]["name"] == "dinov2" and paper["grid"] == 16
    counts = count_parameters(RayModel("cpu"))
    assert 5e6 < counts["total"] < 2e7


# ----------------------------------------------------------------------------------------------
# DINOv2


def test_dinov2_three_layouts_identical(tmp_path):
    torch.manual_seed(0)
    vit = _DinoViT()
    for p in vit.parameters():
        torch.nn.init.normal_(p, std=0.05)
    official = {k: v.clone() for k, v in vit.state_dict().items()}
    assert official["pos_embed"].shape == (1, 1 + 37 * 37, 384) and "mask_token" in official
    torch.save(official, tmp_path / "dinov2_vits14_pretrain.pth")
    from safetensors.torch import save_file

    save_file({k: v for k, v in official.items() if k != "mask_token"}, str(tmp_path / "timm.safetensors"))
    ref = {"feature_extractor.model." + k: v for k, v in official.items()}
    ref["ray_predictor.final_layer.linear.bias"] = torch.zeros(6)
    torch.save({"state_dict": ref, "iteration": 1}, tmp_path / "ckpt.pth")
    images = torch.rand(2, 3, 224, 224) * 2 - 1
    feats = []
    for name in ("dinov2_vits14_pretrain.pth", "timm.safetensors", "ckpt.pth"):
        backbone = DinoV2(tmp_path / name, cache_size=0)
        assert not any(p.requires_grad for p in backbone.parameters())
        feats.append(backbone(images))
    assert feats[0].shape == (2, 384, 16, 16) and torch.isfinite(feats[0]).all()
    assert torch.equal(feats[0], feats[1]) and torch.equal(feats[0], feats[2])
    # a timm file saved at 224 (position table already 16 x 16) gives the same features
    table = backbone.model.interpolate_pos_encoding(16, 16).detach()
    save_file(dict({k: v for k, v in official.items() if k != "mask_token"}, pos_embed=table.contiguous()),
              str(tmp_path / "timm224.safetensors"))
    assert torch.allclose(DinoV2(tmp_path / "timm224.safetensors", cache_size=0)(images), feats[0], atol=1e-5)
    raw = DinoV2(tmp_path / "dinov2_vits14_pretrain.pth", input_norm="none", cache_size=0)(images)
    assert not torch.allclose(raw, feats[0])  # ImageNet normalisation is applied inside by default


def test_dinov2_errors_and_cache(tmp_path, monkeypatch):
    with pytest.raises(FileNotFoundError, match="nothere.pth"):
        load_dinov2_state_dict(tmp_path / "nothere.pth")
    torch.save({"blocks.0.norm1.weight": torch.ones(384)}, tmp_path / "bad.pth")
    with pytest.raises(ValueError, match="missing keys"):
        DinoV2(tmp_path / "bad.pth")
    backbone = DinoV2(cache_size=4)
    calls = []
    real = backbone._compute
    monkeypatch.setattr(backbone, "_compute", lambda x: calls.append(len(x)) or real(x))
    images = torch.rand(3, 3, 224, 224)
    a = backbone(images)
    b = backbone(images[[2, 0]])
    assert calls == [3] and torch.equal(b, a[[2, 0]])


# ----------------------------------------------------------------------------------------------
# inference API


def stub_rays(model: RayModel, scene_cams: dict, monkeypatch) -> None:
    """Make the network return the rays of known cameras for whatever crop boxes it is given."""
    def fake(feats, x_t, ndc, t, valid=None):
        rays = geometry.cameras_to_rays(scene_cams["R"], scene_cams["t"], scene_cams["K"],
                                        scene_cams["boxes"], model.grid)
        return rays.float().unsqueeze(0).expand_as(x_t).clone()

    monkeypatch.setattr(model, "denoise", fake)


def test_predict_cameras_api(tmp_path, monkeypatch):
    model = perturbed_model()
    save_model(model, tmp_path / "m")
    gen = np.random.default_rng(0)
    images = [gen.integers(0, 255, (240, 320, 3), dtype=np.uint8), gen.integers(0, 255, (300, 200, 3),
              dtype=np.uint8), gen.random((256, 256, 3)).astype(np.float32)]
    boxes = [[100, 60, 220, 200], None, [10, 10, 120, 90]]
    inputs = prepare_inputs(images, boxes, 64, 4)
    assert inputs["images"].shape == (3, 3, 64, 64) and inputs["images"].abs().max() <= 1
    side = inputs["crop_boxes"][:, 2] - inputs["crop_boxes"][:, 0]
    assert torch.allclose(side, torch.tensor([140 * 1.15, 200, 110 * 1.15], dtype=torch.float64))
    # known cameras whose K is in pixels of the ORIGINAL images: the API must give them back
    scene = make_scene(3, grid=4, seed=5)
    W = inputs["image_sizes"][:, 0]
    H = inputs["image_sizes"][:, 1]
    K = scene["K"].clone()
    K[:, 0, 2], K[:, 1, 2] = W / 2 + 7, H / 2 - 5
    cams = {"R": scene["R"], "t": scene["t"], "K": K, "boxes": inputs["crop_boxes"]}
    loaded = load_model(tmp_path / "m")
    stub_rays(loaded, cams, monkeypatch)
    centred = predict_cameras(images, boxes, model=loaded, samples=1, steps=3, seed=0)[0]
    assert np.allclose(centred["K"][:, :2, 2], inputs["image_sizes"].numpy() / 2)
    preds = predict_cameras(images, boxes, model=loaded, samples=2, steps=3, seed=0, intrinsics="free")
    assert len(preds) == 2 and preds[0]["score"] <= preds[1]["score"]
    p = preds[0]
    assert p["R"].shape == (3, 3, 3) and p["t"].shape == (3, 3) and p["K"].shape == (3, 3, 3)
    assert np.allclose(p["R"], scene["R"].numpy(), atol=1e-4)
    assert np.allclose(p["t"], scene["t"].numpy(), atol=1e-3)
    assert np.allclose(p["K"], K.numpy(), rtol=1e-4, atol=1e-2)
    assert p["score"] < 1e-4


def test_predict_cameras_input_validation():
    model = perturbed_model()
    img = np.zeros((50, 60, 3), np.uint8)
    with pytest.raises(ValueError, match="at least 2"):
        predict_cameras([img], model=model)
    with pytest.raises(ValueError, match="shape"):
        predict_cameras([img, np.zeros((50, 60), np.uint8)], model=model)
    bad = np.zeros((50, 60, 3), np.float32)
    bad[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        predict_cameras([img, bad], model=model)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        predict_cameras([img, np.full((50, 60, 3), 200.0, np.float32)], model=model)
    with pytest.raises(ValueError, match="dtype"):
        predict_cameras([img, np.zeros((50, 60, 3), np.int32)], model=model)
    with pytest.raises(ValueError, match="boxes"):
        predict_cameras([img, img], boxes=[None], model=model)
    with pytest.raises(ValueError, match="x1 > x0"):
        predict_cameras([img, img], boxes=[None, [10, 10, 5, 20]], model=model)
    with pytest.raises(ValueError, match="method"):
        predict_cameras([img, img], model=model, method="gan")
    with pytest.raises(ValueError, match="samples"):
        predict_cameras([img, img], model=model, samples=0)
