"""The ray transformer: a DiT (Peebles & Xie) over the tokens of all N images of a scene.

Every token is one grid cell of one image: backbone feature | noisy ray (6: direction, moment) | the
cell's NDC coordinates (2), embedded by a 1x1 convolution; fixed sinusoidal encodings of the image
index (base 10000) and the cell index (base 70007) are added; adaLN-Zero blocks conditioned on the
diffusion timestep attend over all N * g * g tokens at once. Module names follow the reference
implementation, so its ``ray_predictor.*`` state_dict loads 1:1.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn


def modulate(x: Tensor, shift: Tensor, scale: Tensor) -> Tensor:
    """adaLN: x (B, L, D) * (1 + scale) + shift, with per-scene shift, scale (B, D)."""
    return x * (1 + scale.unsqueeze(1)) + shift.unsqueeze(1)


def sinusoid_table(n: int, dim: int, base: float) -> Tensor:
    """Fixed encoding (1, n, dim): angle pos / base^(2 (j // 2) / dim), sin on even j, cos on odd j."""
    pos = torch.arange(n, dtype=torch.float64)[:, None]
    j = torch.arange(dim, dtype=torch.float64)[None, :]
    angle = pos / base ** (2 * torch.div(j, 2, rounding_mode="floor") / dim)
    table = torch.where(j % 2 == 0, torch.sin(angle), torch.cos(angle))
    return table.float().unsqueeze(0)


class TimestepEmbedder(nn.Module):
    """Timestep t (B,) -> 256-d sinusoid (cos half first, max period 10000) -> Linear -> SiLU -> Linear."""

    def __init__(self, hidden: int, freq_dim: int = 256) -> None:
        super().__init__()
        self.freq_dim = freq_dim
        self.mlp = nn.Sequential(nn.Linear(freq_dim, hidden), nn.SiLU(), nn.Linear(hidden, hidden))

    def forward(self, t: Tensor) -> Tensor:
        half = self.freq_dim // 2
        k = torch.arange(half, dtype=torch.float32, device=t.device)
        freqs = torch.exp(-math.log(10000.0) * k / half)
        args = t.float()[:, None] * freqs[None]
        return self.mlp(torch.cat([torch.cos(args), torch.sin(args)], dim=-1))


class Attention(nn.Module):
    """Multi-head self-attention, fused qkv (split as 3 x heads x head_dim), scaled dot product."""

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        if dim % heads:
            raise ValueError(f"hidden size {dim} is not divisible by {heads} heads")
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: Tensor, mask: Tensor | None = None) -> Tensor:
        B, L, D = x.shape
        q, k, v = self.qkv(x).reshape(B, L, 3, self.heads, D // self.heads).permute(2, 0, 3, 1, 4)
        x = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        return self.proj(x.transpose(1, 2).reshape(B, L, D))


class Mlp(nn.Module):
    """fc1 -> GELU (tanh approximation) -> fc2."""

    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(F.gelu(self.fc1(x), approximate="tanh"))


class DiTBlock(nn.Module):
    """Transformer block with adaLN-Zero: shift, scale and gate of both branches regressed from c."""

    def __init__(self, hidden: int, heads: int, mlp_ratio: float = 4.0) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(hidden, elementwise_affine=False, eps=1e-6)
        self.attn = Attention(hidden, heads)
        self.norm2 = nn.LayerNorm(hidden, elementwise_affine=False, eps=1e-6)
        self.mlp = Mlp(hidden, int(hidden * mlp_ratio))
        self.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(hidden, 6 * hidden))

    def forward(self, x: Tensor, c: Tensor, mask: Tensor | None = None) -> Tensor:
        shift_msa, scale_msa, gate_msa, shift_mlp, scale_mlp, gate_mlp = self.adaLN_modulation(c).chunk(6, 1)
        x = x + gate_msa.unsqueeze(1) * self.attn(modulate(self.norm1(x), shift_msa, scale_msa), mask)
        x = x + gate_mlp.unsqueeze(1) * self.mlp(modulate(self.norm2(x), shift_mlp, scale_mlp))
        return x


class FinalLayer(nn.Module):
    """Non-affine LayerNorm, adaLN shift/scale from c, Linear(hidden, out); no output activation."""

    def __init__(self, hidden: int, out_channels: int) -> None:
        super().__init__()
        self.norm_final = nn.LayerNorm(hidden, elementwise_affine=False, eps=1e-6)
        self.linear = nn.Linear(hidden, out_channels)
        self.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(hidden, 2 * hidden))

    def forward(self, x: Tensor, c: Tensor) -> Tensor:
        shift, scale = self.adaLN_modulation(c).chunk(2, dim=1)
        return self.linear(modulate(self.norm_final(x), shift, scale))


class PatchEmbed(nn.Module):
    """1x1 convolution from the per-cell input channels to the hidden size (``x_embedder.proj``)."""

    def __init__(self, in_channels: int, hidden: int) -> None:
        super().__init__()
        self.proj = nn.Conv2d(in_channels, hidden, kernel_size=1)

    def forward(self, x: Tensor) -> Tensor:
        return self.proj(x)


class FeaturePositionalEncoding(nn.Module):
    """Adds fixed encodings of the image index (base 10000) and of the cell index (base 70007)."""

    def __init__(self, max_images: int, hidden: int, num_patches: int) -> None:
        super().__init__()
        self.register_buffer("image_pos_table", sinusoid_table(max_images, hidden, 10000.0))
        self.register_buffer("token_pos_table", sinusoid_table(num_patches, hidden, 70007.0))

    def forward(self, x: Tensor) -> Tensor:
        """x (B, N, P, D) -> (B, N * P, D)."""
        B, N, P, D = x.shape
        x = x + self.image_pos_table[0, :N, None, :] + self.token_pos_table[0, None, :P, :]
        return x.reshape(B, N * P, D)


class RayDiT(nn.Module):
    """DiT over N images x g*g cells: tokens (B, N, g*g, in_channels), t (B,) -> (B, N, g*g, out)."""

    def __init__(
        self, in_channels: int, out_channels: int = 6, grid: int = 16, hidden: int = 1152, depth: int = 16,
        heads: int = 16, mlp_ratio: float = 4.0, max_images: int = 8, final_layer: bool = True,
    ) -> None:
        super().__init__()
        self.in_channels, self.out_channels, self.grid = in_channels, out_channels, grid
        self.hidden, self.max_images = hidden, max_images
        self.x_embedder = PatchEmbed(in_channels, hidden)
        self.x_pos_enc = FeaturePositionalEncoding(max_images, hidden, grid * grid)
        self.t_embedder = TimestepEmbedder(hidden)
        self.blocks = nn.ModuleList([DiTBlock(hidden, heads, mlp_ratio) for _ in range(depth)])
        self.final_layer = FinalLayer(hidden, out_channels) if final_layer else None
        self.initialize_weights()

    def initialize_weights(self) -> None:
        """DiT's init: xavier Linear / embedder, N(0, 0.02) time MLP, zeroed adaLN and output layer."""
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.xavier_uniform_(m.weight)
                nn.init.zeros_(m.bias)
        w = self.x_embedder.proj.weight
        nn.init.xavier_uniform_(w.view(w.shape[0], -1))
        nn.init.zeros_(self.x_embedder.proj.bias)
        nn.init.normal_(self.t_embedder.mlp[0].weight, std=0.02)
        nn.init.normal_(self.t_embedder.mlp[2].weight, std=0.02)
        layers = [b.adaLN_modulation[-1] for b in self.blocks]
        if self.final_layer is not None:
            layers += [self.final_layer.adaLN_modulation[-1], self.final_layer.linear]
        for layer in layers:
            nn.init.zeros_(layer.weight)
            nn.init.zeros_(layer.bias)

    def trunk(self, x: Tensor, t: Tensor, valid: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Tokens (B, N, P, C_in), t (B,), optional valid images (B, N) -> hidden (B, N*P, D), c (B, D)."""
        B, N, P, C = x.shape
        if P != self.grid**2 or C != self.in_channels:
            want = f"(B, N, {self.grid ** 2}, {self.in_channels})"
            raise ValueError(f"expected tokens {want}, got {tuple(x.shape)}")
        if N > self.max_images:
            raise ValueError(f"{N} images exceed max_images={self.max_images}: sample in mini-batches")
        x = x.permute(0, 1, 3, 2).reshape(B * N, C, self.grid, self.grid)
        x = self.x_embedder(x).flatten(2).transpose(1, 2).reshape(B, N, P, self.hidden)
        x = self.x_pos_enc(x)
        c = self.t_embedder(t.expand(B) if t.numel() == 1 else t)
        mask = None
        if valid is not None and not bool(valid.all()):
            per_image = valid.bool() if valid.ndim == 2 else valid.bool().any(-1)  # (B, N)
            mask = per_image.repeat_interleave(P, dim=1)[:, None, None, :]  # padded images as keys
        for block in self.blocks:
            x = block(x, c, mask)
        return x, c

    def forward(self, x: Tensor, t: Tensor, valid: Tensor | None = None) -> Tensor:
        B, N, P, _ = x.shape
        h, c = self.trunk(x, t, valid)
        return self.final_layer(h, c).reshape(B, N, P, self.out_channels)
