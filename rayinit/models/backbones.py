"""Image backbones: crops (B, 3, S, S) in [-1, 1] -> per-cell features (B, C, g, g) on the ray grid.

- ``DinoV2``: DINOv2 ViT-S/14 (384-d, frozen), written here in plain torch with DINOv2's own module
  names; weights come from a local file in one of three layouts (see ``load_dinov2_state_dict``),
  never from the network. Output: ``x_norm_patchtokens`` (16 x 16 at 224).
- ``SmallCNN``: a small residual CNN trained from scratch (CPU training), pooled to g x g.
- ``DenseSift`` (rayinit/models/dense_sift.py): hand-crafted, no parameters: dense multi-scale RootSIFT and
  cell colour statistics.
- ``EfficientNetBackbone`` (rayinit/models/efficientnet.py): ImageNet EfficientNet-Lite0 to stride 16,
  weights from an installed wheel, frozen except its last ``trainable_blocks``.

All expose ``feature_dim``, ``grid`` and ``frozen``.
"""

from __future__ import annotations

from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from rayinit.models.dense_sift import DenseSift
from rayinit.models.efficientnet import EfficientNetBackbone
from rayinit.models.feature_cache import FeatureCache

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
DINOV2_PREFIX_REFERENCE = "feature_extractor.model."


# ----------------------------------------------------------------------------------------------
# DINOv2 ViT-S/14


class _DinoAttention(nn.Module):
    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: Tensor) -> Tensor:
        B, L, D = x.shape
        q, k, v = self.qkv(x).reshape(B, L, 3, self.heads, D // self.heads).permute(2, 0, 3, 1, 4)
        return self.proj(F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(B, L, D))


class _LayerScale(nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.ones(dim))

    def forward(self, x: Tensor) -> Tensor:
        return x * self.gamma


class _DinoMlp(nn.Module):
    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(F.gelu(self.fc1(x)))


class _DinoBlock(nn.Module):
    """Pre-norm ViT block with layer scale: x + ls1(attn(norm1 x)), then x + ls2(mlp(norm2 x))."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float = 4.0) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = _DinoAttention(dim, heads)
        self.ls1 = _LayerScale(dim)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = _DinoMlp(dim, int(dim * mlp_ratio))
        self.ls2 = _LayerScale(dim)

    def forward(self, x: Tensor) -> Tensor:
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


class _PatchEmbed(nn.Module):
    def __init__(self, patch: int, dim: int) -> None:
        super().__init__()
        self.proj = nn.Conv2d(3, dim, kernel_size=patch, stride=patch)

    def forward(self, x: Tensor) -> Tensor:
        return self.proj(x).flatten(2).transpose(1, 2)


class _DinoViT(nn.Module):
    """DINOv2's DinoVisionTransformer (no registers, MLP FFN), state_dict names as DINOv2's."""

    def __init__(self, dim: int = 384, depth: int = 12, heads: int = 6, patch: int = 14, pos_grid: int = 37):
        super().__init__()
        self.patch = patch
        self.patch_embed = _PatchEmbed(patch, dim)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + pos_grid * pos_grid, dim))
        self.mask_token = nn.Parameter(torch.zeros(1, dim))  # unused at inference; kept for 1:1 keys
        self.blocks = nn.ModuleList([_DinoBlock(dim, heads) for _ in range(depth)])
        self.norm = nn.LayerNorm(dim, eps=1e-6)

    def interpolate_pos_encoding(self, h: int, w: int) -> Tensor:
        """Position table for an h x w patch grid: bicubic, scale factor (g + 0.1) / M as DINOv2."""
        table = self.pos_embed
        M = int(round((table.shape[1] - 1) ** 0.5))
        if M == h == w:
            return table
        grid = table[:, 1:].float().reshape(1, M, M, -1).permute(0, 3, 1, 2)
        grid = F.interpolate(grid, scale_factor=((h + 0.1) / M, (w + 0.1) / M), mode="bicubic",
                             align_corners=False)
        grid = grid.permute(0, 2, 3, 1).reshape(1, h * w, -1).to(table.dtype)
        return torch.cat([table[:, :1], grid], dim=1)

    def forward_features(self, x: Tensor) -> dict[str, Tensor]:
        B, _, H, W = x.shape
        h, w = H // self.patch, W // self.patch
        x = torch.cat([self.cls_token.expand(B, -1, -1), self.patch_embed(x)], dim=1)
        x = x + self.interpolate_pos_encoding(h, w)
        for block in self.blocks:
            x = block(x)
        x = self.norm(x)
        return {"x_norm_clstoken": x[:, 0], "x_norm_patchtokens": x[:, 1:]}


def _read_any(path: Path) -> dict[str, Tensor]:
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        return load_file(str(path))
    data = torch.load(str(path), map_location="cpu", weights_only=True)
    if isinstance(data, dict) and isinstance(data.get("state_dict"), dict):
        data = data["state_dict"]
    elif isinstance(data, dict) and isinstance(data.get("model"), dict):
        data = data["model"]
    if not isinstance(data, dict):
        raise ValueError(f"{path}: not a state dict (got {type(data).__name__})")
    return data


def load_dinov2_state_dict(path: str | Path) -> dict[str, Tensor]:
    """A local ViT-S/14 weights file -> state dict in DINOv2's key names (``_DinoViT``'s).

    Layouts accepted (found by their keys): the official ``dinov2_vits14*.pth`` (DINOv2 names);
    a timm ``vit_small_patch14_dinov2`` safetensors/pth (same names, no ``mask_token``, position table
    at 37 x 37 or already at the target grid); a reference RayDiffusion checkpoint (dict with
    ``state_dict``, DINOv2 under ``feature_extractor.model.``). Never downloads.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(
            f"DINOv2 weights not found: {path}. Put the official dinov2_vits14_pretrain.pth, a timm "
            "vit_small_patch14_dinov2 .safetensors, or a reference co3d_*.pth there (no download is made)"
        )
    sd = _read_any(path)
    if any(k.startswith(DINOV2_PREFIX_REFERENCE) for k in sd):
        n = len(DINOV2_PREFIX_REFERENCE)
        sd = {k[n:]: v for k, v in sd.items() if k.startswith(DINOV2_PREFIX_REFERENCE)}
    if "register_tokens" in sd or "reg_token" in sd:
        raise ValueError(f"{path}: a DINOv2 model with registers; rayinit uses plain ViT-S/14")
    sd = dict(sd)
    if "mask_token" not in sd and "cls_token" in sd:  # timm drops the (unused) mask token
        sd["mask_token"] = torch.zeros(1, sd["cls_token"].shape[-1], dtype=sd["cls_token"].dtype)
    return sd


class DinoV2(nn.Module):
    """Frozen DINOv2 ViT-S/14 -> ``x_norm_patchtokens`` as (B, 384, g, g), g = image_size / 14.

    ``input_norm``: "imagenet" converts the [-1, 1] crops to ImageNet mean/std (what DINOv2 was trained
    on); "none" feeds the [-1, 1] crops as they are, which is what the reference RayDiffusion code does
    (its transformer was trained on those features, so reference checkpoints need "none").
    Features are memoised per image (content hash) in an LRU of ``cache_size`` entries (``FeatureCache``).
    """

    frozen = True

    def __init__(self, weights: str | Path | None = None, image_size: int = 224, input_norm: str = "imagenet",
                 cache_size: int = 64) -> None:
        super().__init__()
        if input_norm not in ("imagenet", "none"):
            raise ValueError(f"input_norm must be 'imagenet' or 'none', got {input_norm!r}")
        if image_size % 14:
            raise ValueError(f"image_size must be a multiple of 14 for ViT-S/14, got {image_size}")
        self.model = _DinoViT()
        self.feature_dim, self.grid, self.input_norm = 384, image_size // 14, input_norm
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        self.cache = FeatureCache(cache_size)
        if weights is not None:
            self.load_weights(weights)
        self.requires_grad_(False)

    def load_weights(self, path: str | Path) -> None:
        """Load a local weights file in any accepted layout (``load_dinov2_state_dict``), strictly."""
        self.load_state_dict_any(load_dinov2_state_dict(path), source=str(path))

    def load_state_dict_any(self, sd: dict[str, Tensor], source: str = "state dict") -> None:
        """Load DINOv2-named weights; the position table may have any square grid."""
        pos = sd.get("pos_embed")
        if pos is not None and pos.shape != self.model.pos_embed.shape:
            self.model.pos_embed = nn.Parameter(torch.zeros_like(pos, dtype=torch.float32))
        missing, unexpected = self.model.load_state_dict(sd, strict=False)
        if missing or unexpected:
            raise ValueError(f"{source}: DINOv2 ViT-S/14 weights do not match: missing keys "
                             f"{sorted(missing)}, unexpected keys {sorted(unexpected)}")
        self.requires_grad_(False)
        self.cache.clear()

    def train(self, mode: bool = True) -> DinoV2:
        super().train(mode)
        self.model.eval()  # frozen: always inference behaviour
        return self

    def _compute(self, images: Tensor) -> Tensor:
        x = images
        if self.input_norm == "imagenet":
            x = ((x + 1) / 2 - self.mean.to(x)) / self.std.to(x)
        tokens = self.model.forward_features(x)["x_norm_patchtokens"]  # (B, h*w, C), row-major
        B, _, H, W = images.shape
        return tokens.transpose(1, 2).reshape(B, self.feature_dim, H // 14, W // 14)

    @torch.no_grad()
    def forward(self, images: Tensor) -> Tensor:
        return self.cache(images, self._compute)


# ----------------------------------------------------------------------------------------------
# small CNN


class _ResBlock(nn.Module):
    """conv3x3 (stride s) -> GN -> GELU -> conv3x3 -> GN, plus a (strided 1x1) shortcut, then GELU."""

    def __init__(self, cin: int, cout: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.norm1 = nn.GroupNorm(8, cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.norm2 = nn.GroupNorm(8, cout)
        same = cin == cout and stride == 1
        self.skip = nn.Identity() if same else nn.Conv2d(cin, cout, 1, stride, bias=False)

    def forward(self, x: Tensor) -> Tensor:
        y = self.norm2(self.conv2(F.gelu(self.norm1(self.conv1(x)))))
        return F.gelu(y + self.skip(x))


class SmallCNN(nn.Module):
    """From-scratch CNN: 4x4/4 patchify stem, three residual stages (strides 1, 2, 2: 1/16 resolution),
    adaptive average pooling to g x g, a 1x1 projection to ``feature_dim`` and a per-cell LayerNorm."""

    frozen = False

    def __init__(self, feature_dim: int = 256, grid: int = 8,
                 channels: tuple[int, ...] = (32, 64, 128)) -> None:
        super().__init__()
        self.feature_dim, self.grid = feature_dim, grid
        c1, c2, c3 = channels
        self.stem = nn.Sequential(nn.Conv2d(3, c1, 4, 4), nn.GroupNorm(8, c1), nn.GELU())
        self.stages = nn.Sequential(_ResBlock(c1, c1, 1), _ResBlock(c1, c2, 2), _ResBlock(c2, c3, 2))
        self.proj = nn.Conv2d(c3, feature_dim, 1)
        self.norm = nn.LayerNorm(feature_dim)

    def forward(self, images: Tensor) -> Tensor:
        x = F.adaptive_avg_pool2d(self.stages(self.stem(images)), self.grid)
        x = self.proj(x)
        return self.norm(x.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)


def build_backbone(cfg: dict) -> nn.Module:
    """Backbone from a model config's ``backbone`` section:
    {"name": "dinov2" | "cnn" | "sift" | "efficientnet", ...}."""
    name = cfg.get("name")
    if name == "dinov2":
        return DinoV2(cfg.get("weights"), cfg.get("image_size", 224), cfg.get("input_norm", "imagenet"),
                      cfg.get("cache_size", 64))
    if name == "cnn":
        return SmallCNN(cfg.get("feature_dim", 256), cfg["grid"], tuple(cfg.get("channels", (32, 64, 128))))
    if name == "sift":
        return DenseSift(cfg["grid"], cfg.get("scales", (1, 2, 4)), cfg.get("cache_size", 0))
    if name == "efficientnet":
        return EfficientNetBackbone(cfg["grid"], cfg.get("trainable_blocks", 0), cfg.get("cache_size", 0))
    raise ValueError(f"unknown backbone {name!r} (expected 'dinov2', 'cnn', 'sift' or 'efficientnet')")
