"""Loading the reference RayDiffusion release: a checkpoint written in its exact layout (random
weights; key names and shapes taken from the reference code, not from rayinit), every key used,
and its PyTorch3D-convention rays turned into rayinit's cameras."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rayinit import conventions, geometry
from rayinit.models import load_model, predict_cameras, prepare_inputs
from rayinit.models.raymodel import RayModel
from rayinit.models.reference import parse_simple_yaml, reference_config

torch.set_num_threads(2)

# the release's hydra/config.yaml (reference defaults; depth shrunk to keep the test small)
CONFIG_YAML = """\
training:
  resume: False  # If True, must set hydra.run.dir accordingly
  pretrain_path: ""
  lr: 1e-4
  mixed_precision: True
  batch_size: 8
  translation_scale: 1.0
  regression: {regression}
  normalize_first_camera: False

model:
  pred_x0: True
  model_type: dit
  num_patches_x: 16
  num_patches_y: 16
  depth: {depth}
  num_images: 8
  feature_extractor: dino
  append_ndc: True

noise_scheduler:
  type: linear
  max_timesteps: 100
  beta_start: 0.0001
  beta_end: 0.2

hydra:
  run:
    dir: ./output/${{now:%m%d_%H%M%S_%f}}${{training.job_key}}
  output_subdir: hydra
"""


def reference_layout(depth: int, num_images: int = 8, grid: int = 16) -> dict[str, tuple[int, ...]]:
    """Key -> shape of RayDiffuser.state_dict() (DiT hidden 1152, 16 heads; DINOv2 ViT-S/14 hub model)."""
    H, F = 1152, 384
    shapes = {
        "ray_predictor.x_embedder.proj.weight": (H, F + 6 + 2, 1, 1),  # timm PatchEmbed, patch 1
        "ray_predictor.x_embedder.proj.bias": (H,),
        "ray_predictor.x_pos_enc.image_pos_table": (1, num_images, H),
        "ray_predictor.x_pos_enc.token_pos_table": (1, grid * grid, H),
        "ray_predictor.t_embedder.mlp.0.weight": (H, 256),
        "ray_predictor.t_embedder.mlp.0.bias": (H,),
        "ray_predictor.t_embedder.mlp.2.weight": (H, H),
        "ray_predictor.t_embedder.mlp.2.bias": (H,),
        "ray_predictor.final_layer.linear.weight": (6, H),
        "ray_predictor.final_layer.linear.bias": (6,),
        "ray_predictor.final_layer.adaLN_modulation.1.weight": (2 * H, H),
        "ray_predictor.final_layer.adaLN_modulation.1.bias": (2 * H,),
        "noise_scheduler.betas": (100,),
        "noise_scheduler.alphas": (100,),
        "noise_scheduler.alphas_cumprod": (100,),
        "feature_extractor.model.cls_token": (1, 1, F),
        "feature_extractor.model.pos_embed": (1, 1 + 37 * 37, F),
        "feature_extractor.model.mask_token": (1, F),
        "feature_extractor.model.patch_embed.proj.weight": (F, 3, 14, 14),
        "feature_extractor.model.patch_embed.proj.bias": (F,),
        "feature_extractor.model.norm.weight": (F,),
        "feature_extractor.model.norm.bias": (F,),
    }
    for i in range(depth):
        b = f"ray_predictor.blocks.{i}."
        shapes.update({b + "attn.qkv.weight": (3 * H, H), b + "attn.qkv.bias": (3 * H,),
                       b + "attn.proj.weight": (H, H), b + "attn.proj.bias": (H,),
                       b + "mlp.fc1.weight": (4 * H, H), b + "mlp.fc1.bias": (4 * H,),
                       b + "mlp.fc2.weight": (H, 4 * H), b + "mlp.fc2.bias": (H,),
                       b + "adaLN_modulation.1.weight": (6 * H, H), b + "adaLN_modulation.1.bias": (6 * H,)})
    for i in range(12):
        b = f"feature_extractor.model.blocks.{i}."
        shapes.update({b + "norm1.weight": (F,), b + "norm1.bias": (F,),
                       b + "attn.qkv.weight": (3 * F, F), b + "attn.qkv.bias": (3 * F,),
                       b + "attn.proj.weight": (F, F), b + "attn.proj.bias": (F,),
                       b + "ls1.gamma": (F,), b + "norm2.weight": (F,), b + "norm2.bias": (F,),
                       b + "mlp.fc1.weight": (4 * F, F), b + "mlp.fc1.bias": (4 * F,),
                       b + "mlp.fc2.weight": (F, 4 * F), b + "mlp.fc2.bias": (F,), b + "ls2.gamma": (F,)})
    return shapes


def reference_table(n: int, d: int, base: float) -> torch.Tensor:
    """The reference FeaturePositionalEncoding table: pos / base^(2 (j // 2) / d), sin even, cos odd."""
    table = np.array([[pos / np.power(base, 2 * (j // 2) / d) for j in range(d)] for pos in range(n)])
    table[:, 0::2] = np.sin(table[:, 0::2])
    table[:, 1::2] = np.cos(table[:, 1::2])
    return torch.FloatTensor(table).unsqueeze(0)


def reference_state_dict(depth: int, seed: int = 0) -> dict[str, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    sd = {k: 0.02 * torch.randn(s, generator=gen) for k, s in reference_layout(depth).items()}
    betas = torch.linspace(1e-4, 0.2, 100, dtype=torch.float32)
    sd["noise_scheduler.betas"], sd["noise_scheduler.alphas"] = betas, 1 - betas
    sd["noise_scheduler.alphas_cumprod"] = torch.cumprod(1 - betas, 0)
    sd["ray_predictor.x_pos_enc.image_pos_table"] = reference_table(8, 1152, 10000)
    sd["ray_predictor.x_pos_enc.token_pos_table"] = reference_table(256, 1152, 70007)
    return sd


def write_release(root, name: str = "co3d_diffusion", depth: int = 1, regression: bool = False,
                  sd: dict | None = None):
    folder = root / "models" / name
    (folder / "checkpoints").mkdir(parents=True)
    (folder / "hydra").mkdir()
    sd = reference_state_dict(depth) if sd is None else sd
    torch.save({"epoch": 3, "elapsed": 12.5, "iteration": 450000, "state_dict": sd, "wandb_id": "abc123",
                "optimizer": {"state": {}, "param_groups": [{"lr": 1e-4, "params": [0, 1]}]},
                "gradscaler": {"scale": 65536.0, "growth_factor": 2.0}},
               folder / "checkpoints" / "ckpt_00450000.pth")
    (folder / "hydra" / "config.yaml").write_text(CONFIG_YAML.format(depth=depth, regression=regression))
    return folder, sd


@pytest.fixture(scope="module")
def release(tmp_path_factory):
    return write_release(tmp_path_factory.mktemp("ref"))


# ----------------------------------------------------------------------------------------------


def test_parse_config():
    cfg = parse_simple_yaml(CONFIG_YAML.format(depth=16, regression=False))
    assert cfg["model"]["depth"] == 16 and cfg["model"]["pred_x0"] is True
    assert cfg["noise_scheduler"]["beta_start"] == pytest.approx(1e-4) and cfg["training"]["lr"] == 1e-4
    assert cfg["training"]["pretrain_path"] == "" and cfg["hydra"]["output_subdir"] == "hydra"
    ours = reference_config(cfg)
    want = {"hidden": 1152, "depth": 16, "heads": 16, "mlp_ratio": 4.0, "max_images": 8}
    assert ours["transformer"] == want
    assert ours["mode"] == "diffusion" and ours["prediction"] == "x0" and ours["grid"] == 16
    assert ours["backbone"]["input_norm"] == "none" and ours["ray_frame"] == "pytorch3d"


def test_positional_tables_match_reference_formula():
    model = RayModel(reference_config(parse_simple_yaml(CONFIG_YAML.format(depth=1, regression=False))))
    enc = model.ray_predictor.x_pos_enc
    assert torch.allclose(enc.image_pos_table, reference_table(8, 1152, 10000), atol=1e-6)
    assert torch.allclose(enc.token_pos_table, reference_table(256, 1152, 70007), atol=1e-6)


def test_every_key_used(release):
    folder, sd = release
    for source in (folder, folder / "checkpoints" / "ckpt_00450000.pth"):
        model = load_model(source)
        own = model.state_dict()
        assert set(own) == set(sd)
        assert all(torch.equal(own[k], sd[k]) for k in sd)
    assert model.mode == "diffusion" and model.config["prediction"] == "x0"
    assert model.feature_extractor.input_norm == "none"  # the reference feeds [-1, 1] crops to DINOv2
    ndc = geometry.ndc_coordinates(torch.tensor([[0.0, 0, 200, 200], [50, 20, 250, 220]]),
                                   torch.tensor([[300.0, 240], [300, 240]]), 16).float()
    rays = model.sample(ndc, images=torch.rand(2, 3, 224, 224) * 2 - 1, method="regression")
    assert rays.shape == (1, 2, 256, 6) and torch.isfinite(rays).all()


def test_layout_errors(tmp_path):
    sd = reference_state_dict(0)  # no DiT blocks: small files
    extra = dict(sd, **{"ray_predictor.blocks.0.attn.qkv.weight": torch.zeros(3456, 1152)})
    folder, _ = write_release(tmp_path / "a", sd=extra, depth=0)
    with pytest.raises(ValueError, match=r"unexpected keys: ray_predictor\.blocks\.0\.attn\.qkv\.weight"):
        load_model(folder)
    missing = {k: v for k, v in sd.items() if k != "feature_extractor.model.blocks.3.ls1.gamma"}
    folder, _ = write_release(tmp_path / "b", sd=missing, depth=0)
    with pytest.raises(ValueError, match=r"missing keys: feature_extractor\.model\.blocks\.3\.ls1\.gamma"):
        load_model(folder)
    wrong = dict(sd, **{"ray_predictor.final_layer.linear.weight": torch.zeros(12, 1152)})
    folder, _ = write_release(tmp_path / "c", sd=wrong, depth=0)
    with pytest.raises(ValueError, match=r"shape mismatches: ray_predictor\.final_layer\.linear\.weight"):
        load_model(folder)
    sched = dict(sd, **{"noise_scheduler.betas": sd["noise_scheduler.betas"] * 2})
    folder, _ = write_release(tmp_path / "d", sd=sched, depth=0)
    with pytest.raises(ValueError, match="noise_scheduler.betas"):
        load_model(folder)
    folder, _ = write_release(tmp_path / "e", sd=sd, depth=0)
    (folder / "hydra" / "config.yaml").unlink()
    with pytest.raises(FileNotFoundError, match=r"hydra/config\.yaml"):
        load_model(folder)
    with pytest.raises(FileNotFoundError, match="checkpoints"):
        load_model(tmp_path)


# ----------------------------------------------------------------------------------------------
# conventions


def reference_crop_ndc(box: np.ndarray, size: tuple[int, int], grid: int = 16) -> np.ndarray:
    """The reference's crop_parameters (co3d_v2.py) and compute_ndc_coordinates (rays.py), (g*g, 2)."""
    width, height = size
    crop_center = (box[:2] + box[2:]) / 2
    length = max(width, height)
    s = length / min(width, height)
    crop_center = crop_center + (length - np.array([width, height])) / 2
    cc = s - 2 * s * crop_center / length
    crop_width = 2 * s * (box[2] - box[0]) / length
    cc_x, cc_y = -cc[0], -cc[1]
    d = 1 / grid
    y, x = np.meshgrid(np.linspace(1 - d, -(1 - d), grid), np.linspace(1 - d, -(1 - d), grid), indexing="ij")
    return np.stack([x * crop_width / 2 - cc_x, y * crop_width / 2 - cc_y], -1).reshape(-1, 2)


def pytorch3d_rays(R, T, focal, pp, ndc):
    """Reference cameras_to_rays: unproject NDC points at depth 1 with PerspectiveCameras (row-vector
    X_cam = X_world R + T, x_ndc = f X / Z + p), direction = point - centre (unit), moment = centre x d."""
    xy = (ndc - pp[:, None, :]) / focal[:, None, :]
    X_cam = torch.cat([xy, torch.ones_like(xy[..., :1])], dim=-1)
    X_world = (X_cam - T[:, None, :]) @ R.transpose(1, 2)
    C = -(T[:, None, :] @ R.transpose(1, 2))
    d = torch.nn.functional.normalize(X_world - C, dim=-1)
    return torch.cat([d, torch.linalg.cross(C.expand_as(d), d, dim=-1)], dim=-1)


def normalised_cameras(n: int, seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    c = torch.nn.functional.normalize(torch.randn(n, 3, generator=gen, dtype=torch.float64), dim=-1) * 3
    z = torch.nn.functional.normalize(-c, dim=-1)
    up = torch.randn(n, 3, generator=gen, dtype=torch.float64)
    x = torch.nn.functional.normalize(torch.linalg.cross(up, z, dim=-1), dim=-1)
    R = torch.stack([x, torch.linalg.cross(z, x, dim=-1), z], dim=-2)
    R, t, _ = geometry.normalize_scene(R, -(R @ c[..., None])[..., 0])
    return R, t


@pytest.mark.parametrize("regression", [False, True])
def test_reference_rays_give_internal_cameras(tmp_path, monkeypatch, regression):
    folder, _ = write_release(tmp_path, name="co3d_regression" if regression else "co3d_diffusion",
                              regression=regression)
    model = load_model(folder)
    assert model.mode == ("regression" if regression else "diffusion")
    gen = np.random.default_rng(1)
    sizes = [(320, 240), (200, 300), (256, 256)]
    images = [gen.integers(0, 255, (h, w, 3), dtype=np.uint8) for w, h in sizes]
    boxes = [[100, 60, 220, 200], None, [30, 40, 150, 140]]
    inputs = prepare_inputs(images, boxes, 224, 16)
    for i, (box, size) in enumerate(zip(inputs["crop_boxes"].numpy(), sizes, strict=True)):
        assert np.allclose(inputs["ndc"][i].numpy(), reference_crop_ndc(box, size), atol=1e-9)
    # ground truth in rayinit's normalised frame, expressed in the reference's (camera 0: R_p3d = I)
    R, t = normalised_cameras(3)
    K = torch.tensor([[[280.0, 0, 165], [0, 280, 118], [0, 0, 1]],
                      [[250.0, 0, 100], [0, 250, 150], [0, 0, 1]],
                      [[300.0, 0, 128], [0, 300, 128], [0, 0, 1]]], dtype=torch.float64)
    flip = np.diag([-1.0, -1.0, 1.0])
    R_ref = R.numpy() @ flip  # X_reference = flip X_rayinit
    R_p3d, T_p3d, focal, pp = conventions.to_pytorch3d(R_ref, t.numpy(), K.numpy(), np.array(sizes))
    assert np.allclose(R_p3d[0], np.eye(3), atol=1e-9)
    seen = {}

    def fake(feats, x_t, ndc, t_step, valid=None):
        assert feats.shape[-1] == 384 and x_t.shape[-1] == 6 and ndc.shape[-1] == 2
        seen.setdefault("t", []).append(int(t_step))
        rays = pytorch3d_rays(*(torch.as_tensor(a) for a in (R_p3d, T_p3d, focal, pp)), ndc[0].double())
        return rays.float().unsqueeze(0).expand_as(x_t).clone()

    monkeypatch.setattr(model, "denoise", fake)
    pred = predict_cameras(images, boxes, model=model, steps=3, intrinsics="free")[0]
    assert seen["t"] == ([99] if regression else [99, 64, 29])
    assert np.allclose(pred["R"], R.numpy(), atol=1e-4)
    assert np.allclose(pred["t"], t.numpy(), atol=1e-3)
    assert np.allclose(pred["K"], K.numpy(), rtol=1e-4, atol=0.02)


def test_guidance_round_trips_the_reference_ray_frame(release):
    """The sampler guide on a reference model: rays of true cameras in the reference frame (PyTorch3D
    normalised world) -> internal cameras -> guidance on exact matches (already at its minimum) -> rays
    re-rendered in the reference frame: the same rays, and the energy of the true cameras ~0."""
    from rayinit.guidance import RayGuide

    model = load_model(release[0])
    sizes = [(320, 240), (200, 300), (256, 256)]
    gen = np.random.default_rng(2)
    images = [gen.integers(0, 255, (h, w, 3), dtype=np.uint8) for w, h in sizes]
    inputs = prepare_inputs(images, [[100, 60, 220, 200], None, [30, 40, 150, 140]], 224, 16)
    R, t = normalised_cameras(3, seed=4)
    K = torch.tensor([[[280.0, 0, 160], [0, 280, 120], [0, 0, 1]],  # principal points at the centres
                      [[250.0, 0, 100], [0, 250, 150], [0, 0, 1]],
                      [[300.0, 0, 128], [0, 300, 128], [0, 0, 1]]], dtype=torch.float64)
    points = gen.uniform(-0.5, 0.5, (300, 3))
    x = np.einsum("nij,mj->nmi", R.numpy(), points) + t.numpy()[:, None]
    px = np.einsum("nij,nmj->nmi", K.numpy(), x)
    px = px[..., :2] / px[..., 2:]
    matches = {(i, j): (px[i], px[j]) for i in range(3) for j in range(i + 1, 3)}
    rays = geometry.cameras_to_rays(R, t, K, inputs["crop_boxes"].double(), model.grid)
    x0 = model.from_internal_rays(rays)[None]  # (1, N, P, 6) in the reference frame
    assert not torch.allclose(x0, rays[None])  # the frames differ
    guide = RayGuide(inputs["crop_boxes"], inputs["image_sizes"], model.grid, matches, "sampler",
                     model.to_internal_rays, model.from_internal_rays)
    out = guide(x0, 29)
    assert float(guide.energy[0]) < 1e-6
    torch.testing.assert_close(out, x0, atol=2e-4, rtol=0)
