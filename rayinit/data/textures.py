"""Procedural textures (albedo of 3-D texture coordinates) and environment backgrounds, vectorised numpy.

All per-point arrays are channel-first, (3, M) float32: numpy is fast on (3, 3) @ (3, M) and on rows, and
very slow on (M, 3) @ (3, 3). A material maps texture coordinates ``p`` (3, M) and texture-space normals
``n`` (3, M) to albedo (3, M) in [0, 1]. An environment maps unit world ray directions (3, M) to background
colours, so the background of every view is consistent with its camera.
"""

from __future__ import annotations

import colorsys
import functools
import glob
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

PERIOD = 32  # lattice period of the value noise, in cells
PHOTO_SUFFIXES = (".jpg", ".jpeg", ".png")


class ValueNoise:
    """3-D value noise on a periodic random lattice (smoothstep-interpolated, values in [0, 1]) and fBm."""

    def __init__(self, rng: np.random.Generator, octaves: int = 6) -> None:
        table = rng.random((PERIOD,) * 3, dtype=np.float32)
        padded = np.pad(table, ((0, 1), (0, 1), (0, 1)), mode="wrap")  # corner + 1 needs no wrap-around
        # each entry holds the pair (z, z + 1) as one complex64, so a lookup gathers 4 times, not 8
        self.pairs = (padded[:, :, :-1] + 1j * padded[:, :, 1:]).astype(np.complex64).reshape(-1)
        self.rotations = Rotation.random(octaves, random_state=rng).as_matrix().astype(np.float32)
        self.offsets = rng.uniform(0, PERIOD, (octaves, 3)).astype(np.float32)

    def __call__(self, p: np.ndarray) -> np.ndarray:
        """Noise at points p (3, M) float32 -> (M,) float32."""
        fl = np.floor(p)
        f = p - fl
        f = f * f * (3.0 - 2.0 * f)
        i = fl.astype(np.int32) & (PERIOD - 1)
        sy, sx = PERIOD, (PERIOD + 1) * PERIOD
        base = i[0] * sx + i[1] * sy + i[2]
        take = self.pairs.take
        fx, fy, fz = f[0], f[1], f[2]
        c00, c10, c01, c11 = take(base), take(base + sx), take(base + sy), take(base + sx + sy)
        y0 = c00 + (c10 - c00) * fx
        y1 = c01 + (c11 - c01) * fx
        z = y0 + (y1 - y0) * fy
        return z.real + (z.imag - z.real) * fz

    def fbm(self, p: np.ndarray, octaves: int = 4, gain: float = 0.5) -> np.ndarray:
        """Fractal sum of ``octaves`` rotated octaves at p (3, M), contrast-stretched to about [0, 1]."""
        total = np.zeros(p.shape[1], np.float32)
        amp, norm, q = 1.0, 0.0, np.asarray(p, np.float32)
        for k in range(octaves):
            total += amp * self(mat3(self.rotations[k], q) + self.offsets[k][:, None])
            norm += amp
            amp *= gain
            q = q * 2.03
        return np.clip((total / norm - 0.5) * (2.2 + 0.3 * octaves) + 0.5, 0.0, 1.0)


def mat3(a: np.ndarray, p: np.ndarray) -> np.ndarray:
    """a (3, 3) or (3,) times channel-first p (3, M) -> (3, M) or (M,), without BLAS (multi-threaded BLAS
    stalls for milliseconds on these thin products when the cores are busy, e.g. in data-loader workers)."""
    a = np.asarray(a, p.dtype)
    return np.einsum("ij,jm->im" if a.ndim == 2 else "j,jm->m", a, p)


def random_color(rng: np.random.Generator, sat: tuple[float, float] = (0.15, 1.0),
                 val: tuple[float, float] = (0.35, 1.0)) -> np.ndarray:
    """A random RGB colour (3,) float32 from uniform hue and the given saturation / value ranges."""
    return np.array(colorsys.hsv_to_rgb(rng.random(), rng.uniform(*sat), rng.uniform(*val)), np.float32)


def contrasting_color(rng: np.random.Generator, c: np.ndarray) -> np.ndarray:
    """A random colour that differs clearly from ``c`` in brightness or hue."""
    for _ in range(20):
        d = random_color(rng)
        if np.abs(d - c).sum() > 0.6:
            return d
    return (1.0 - c).astype(np.float32)


def ramp(v: np.ndarray, colors: np.ndarray) -> np.ndarray:
    """Piecewise-linear colour ramp: v (M,) in [0, 1] over K colours (K, 3) -> (3, M)."""
    x = v * (len(colors) - 1)
    i = np.minimum(x.astype(np.int32), len(colors) - 2)
    w = x - i
    c = np.ascontiguousarray(colors.T)
    return np.stack([c[k].take(i) * (1.0 - w) + c[k].take(i + 1) * w for k in range(3)])


def _random_direction(rng: np.random.Generator) -> np.ndarray:
    d = rng.normal(size=3)
    return (d / np.linalg.norm(d)).astype(np.float32)


class Material:
    """Base class: ``albedo(p, n)`` -> (3, M) float32; ``needs_normal`` when n is used; ``symmetric``
    when the texture is invariant to rotations about the texture z axis."""

    needs_normal = False
    symmetric = False
    name = "material"

    def albedo(self, p: np.ndarray, n: np.ndarray | None) -> np.ndarray:
        raise NotImplementedError


class Flat(Material):
    symmetric = True
    name = "flat"

    def __init__(self, color: np.ndarray) -> None:
        self.color = np.asarray(color, np.float32)

    def albedo(self, p, n):
        return np.broadcast_to(self.color[:, None], (3, p.shape[1]))


class Stripes(Material):
    """Parallel stripes of 2-3 colours along ``direction``; optionally wobbled by noise."""

    name = "stripes"

    def __init__(self, colors, direction, freq: float, noise: ValueNoise | None = None, wobble: float = 0.0):
        self.colors, self.direction, self.freq = np.asarray(colors, np.float32), direction, freq
        self.noise, self.wobble = noise, wobble
        self.symmetric = bool(abs(direction[2]) > 0.999 and wobble == 0)

    def albedo(self, p, n):
        s = mat3(self.direction, p) * self.freq
        if self.noise is not None and self.wobble:
            s = s + self.wobble * self.noise.fbm(p * 1.5, 2)
        idx = (np.floor(s).astype(np.int32)) % len(self.colors)
        return np.ascontiguousarray(self.colors.T)[:, idx]


class Checker(Material):
    name = "checker"

    def __init__(self, colors, rotation: np.ndarray, freq: float) -> None:
        self.colors, self.rotation, self.freq = np.asarray(colors, np.float32), rotation, freq

    def albedo(self, p, n):
        q = np.floor(mat3(self.rotation, p) * self.freq).astype(np.int32)
        return np.ascontiguousarray(self.colors.T)[:, (q[0] + q[1] + q[2]) & 1]


class Noise(Material):
    """fBm noise through a colour ramp; ``levels`` > 0 posterises it into sharp-edged blobs."""

    name = "noise"

    def __init__(self, noise: ValueNoise, colors, freq: float, octaves: int, levels: int = 0) -> None:
        self.noise, self.colors, self.freq, self.octaves, self.levels = noise, colors, freq, octaves, levels

    def albedo(self, p, n):
        v = self.noise.fbm(p * self.freq, self.octaves)
        if self.levels:
            v = np.minimum(np.floor(v * self.levels), self.levels - 1) / max(self.levels - 1, 1)
        return ramp(v.astype(np.float32), self.colors)


class Marble(Material):
    name = "marble"

    def __init__(self, noise: ValueNoise, colors, direction, freq: float, warp: float) -> None:
        self.noise, self.colors, self.direction, self.freq, self.warp = noise, colors, direction, freq, warp

    def albedo(self, p, n):
        s = mat3(self.direction, p) * self.freq + self.warp * self.noise.fbm(p * 2.0, 3)
        return ramp((0.5 + 0.5 * np.sin(s)).astype(np.float32), self.colors)


class Photo(Material):
    """Triplanar projection of a photo (mirrored repeat), blended by the texture-space normal."""

    needs_normal = True
    name = "photo"

    def __init__(self, image: np.ndarray, scale: float, rotation: np.ndarray, offset: np.ndarray) -> None:
        self.planes, self.scale, self.rotation = channel_planes(image), scale, rotation
        self.offset = np.asarray(offset, np.float32)[:, None]

    def albedo(self, p, n):
        q = mat3(self.rotation, p) * self.scale + self.offset
        m = mat3(self.rotation, n) ** 2
        m *= m
        m /= m.sum(axis=0) + 1e-8
        out = lookup_mirrored(self.planes, q[1], q[2]) * m[0]
        out += lookup_mirrored(self.planes, q[0], q[2]) * m[1]
        out += lookup_mirrored(self.planes, q[0], q[1]) * m[2]
        return out


def channel_planes(image: np.ndarray) -> np.ndarray:
    """An (h, w, 3) image as contiguous channel planes (3, h, w) float32."""
    return np.ascontiguousarray(np.moveaxis(np.asarray(image, np.float32), -1, 0))


def lookup_mirrored(planes: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Nearest-neighbour lookup of (3, h, w) planes at u, v (M,) with mirrored repeat (period 2) -> (3, M)."""
    _, h, w = planes.shape
    u = np.abs(np.mod(u, 2.0) - 1.0)
    v = np.abs(np.mod(v, 2.0) - 1.0)
    flat = np.minimum((v * h).astype(np.int32), h - 1) * w + np.minimum((u * w).astype(np.int32), w - 1)
    return planes.reshape(3, -1)[:, flat]


class Grime(Material):
    """Another material darkened / tinted by low-contrast noise (dirt, wear)."""

    name = "grime"

    def __init__(self, base: Material, noise: ValueNoise, freq: float, amount: float) -> None:
        self.base, self.noise, self.freq, self.amount = base, noise, freq, amount
        self.needs_normal, self.symmetric = base.needs_normal, False
        self.name = f"{base.name}+grime"

    def albedo(self, p, n):
        g = 1.0 - self.amount * self.noise.fbm(p * self.freq, 2)
        return self.base.albedo(p, n) * g


def random_material(rng: np.random.Generator, noise: ValueNoise, photos: Sequence[np.ndarray] = (),
                    symmetric: bool = False) -> Material:
    """A random material; with ``symmetric`` one invariant to rotations about the texture z axis."""
    c0 = random_color(rng)
    colors = np.stack([c0, contrasting_color(rng, c0), random_color(rng)])
    if symmetric:
        if rng.random() < 0.5:
            return Flat(c0)
        return Stripes(colors[: rng.integers(2, 4)], np.array([0, 0, 1], np.float32), rng.uniform(1.5, 6))
    kinds = ["flat", "stripes", "checker", "noise", "blobs", "marble", "leaves"]
    weights = [0.07, 0.14, 0.1, 0.16, 0.14, 0.08, 0.16]
    if photos:
        kinds.append("photo")
        weights.append(0.3)
    kind = rng.choice(kinds, p=np.asarray(weights) / sum(weights))
    if kind == "flat":
        mat: Material = Flat(c0)
    elif kind == "stripes":
        wobble = rng.uniform(0.5, 3.0) if rng.random() < 0.4 else 0.0
        n_colors = rng.integers(2, 4)
        mat = Stripes(colors[:n_colors], _random_direction(rng), rng.uniform(1.5, 8), noise, wobble)
    elif kind == "checker":
        mat = Checker(colors[:2], Rotation.random(random_state=rng).as_matrix().astype(np.float32),
                      rng.uniform(1.5, 6))
    elif kind in ("noise", "blobs"):
        levels = int(rng.integers(2, 5)) if kind == "blobs" else 0
        mat = Noise(noise, colors, rng.uniform(1.0, 5.0), int(rng.integers(2, 5)), levels)
    elif kind == "marble":
        mat = Marble(noise, colors[:2], _random_direction(rng), rng.uniform(2, 8), rng.uniform(1, 6))
    elif kind == "leaves":
        rotation = Rotation.random(random_state=rng).as_matrix().astype(np.float32)
        mat = Photo(dead_leaves(rng), rng.uniform(0.2, 0.5), rotation, rng.uniform(0, 2, 3))
        mat.name = "leaves"
    else:
        photo = photos[int(rng.integers(len(photos)))]
        # about one photo pixel per screen pixel at typical framings (no mip-mapping: avoid minification)
        rotation = Rotation.random(random_state=rng).as_matrix().astype(np.float32)
        mat = Photo(photo, rng.uniform(0.2, 0.5), rotation, rng.uniform(0, 2, 3))
    if kind not in ("photo", "leaves") and rng.random() < 0.35:
        mat = Grime(mat, noise, rng.uniform(1, 6), rng.uniform(0.2, 0.5))
    return mat


def dead_leaves(rng: np.random.Generator, size: int = 256, n: int = 400) -> np.ndarray:
    """A 'dead leaves' image (size, size, 3) float32: overlapping discs and squares of random colours with
    power-law sizes; photo-like multi-scale edges and corners, no photos needed."""
    canvas = np.empty((size, size, 3), np.float32)
    canvas[:] = random_color(rng)
    radii = np.clip(size * 0.01 * rng.pareto(1.5, n) + size * 0.01, 1, size * 0.25)
    for r, (x, y), disc in zip(np.sort(radii)[::-1], rng.uniform(0, size, (n, 2)), rng.random(n) < 0.6,
                               strict=True):
        color = tuple(float(c) for c in random_color(rng, val=(0.3, 1.0)))
        if disc:
            cv2.circle(canvas, (int(x), int(y)), int(r), color, -1, lineType=cv2.LINE_AA)
        else:
            cv2.rectangle(canvas, (int(x - r), int(y - r)), (int(x + r), int(y + r)), color, -1)
    return canvas


# backgrounds: functions of the world ray direction


class Environment:
    """Background colour as a function of unit world ray directions (3, M) -> (3, M) float32."""

    name = "environment"

    def __call__(self, d: np.ndarray) -> np.ndarray:
        raise NotImplementedError


class FlatEnvironment(Environment):
    name = "flat"

    def __init__(self, color: np.ndarray) -> None:
        self.color = color

    def __call__(self, d):
        return np.broadcast_to(self.color[:, None], (3, d.shape[1]))


class GradientEnvironment(Environment):
    """Sky-like gradient over elevation about ``up`` through three colours (below, horizon, above)."""

    name = "gradient"

    def __init__(self, colors: np.ndarray, up: np.ndarray, sharpness: float) -> None:
        self.colors, self.up, self.sharpness = colors, up, sharpness

    def __call__(self, d):
        v = np.clip(0.5 + 0.5 * np.tanh(self.sharpness * mat3(self.up, d)), 0.0, 1.0)
        return ramp(v.astype(np.float32), self.colors)


class PanoramaEnvironment(Environment):
    """Equirectangular panorama (H, 2H, 3), rotated by ``rotation``, nearest-neighbour lookup."""

    def __init__(self, image: np.ndarray, rotation: np.ndarray, name: str) -> None:
        self.planes, self.rotation, self.name = channel_planes(image), rotation, name

    def __call__(self, d):
        q = mat3(self.rotation, d)
        _, h, w = self.planes.shape
        az = np.arctan2(q[1], q[0]) * (0.5 / np.pi) + 0.5
        el = np.arccos(np.clip(q[2], -1.0, 1.0)) * (1.0 / np.pi)
        flat = np.minimum((el * h).astype(np.int32), h - 1) * w + np.minimum((az * w).astype(np.int32), w - 1)
        return self.planes.reshape(3, -1)[:, flat]


class CubePhotoEnvironment(Environment):
    """A photo on the six faces of a rotated cube around the scene (mirrored repeat, no pole pinch)."""

    name = "photo"

    def __init__(self, image: np.ndarray, rotation: np.ndarray, zoom: float) -> None:
        self.planes, self.rotation, self.zoom = channel_planes(image), rotation, zoom

    def __call__(self, d):
        x, y, z = mat3(self.rotation, d)
        ax, ay, az = np.abs(x), np.abs(y), np.abs(z)
        on_x = (ax >= ay) & (ax >= az)
        on_y = ~on_x & (ay >= az)
        # face coordinates (other two components / major one), signed so opposite faces differ
        major = np.where(on_x, x, np.where(on_y, y, z))
        u = np.where(on_x, y, np.where(on_y, z, x)) / major
        v = np.where(on_x, z, np.where(on_y, x, y)) / np.abs(major)
        return lookup_mirrored(self.planes, 0.5 + 0.5 * self.zoom * u, 0.5 + 0.5 * self.zoom * v)


def _sphere_grid(h: int, w: int) -> np.ndarray:
    """Unit directions at the pixel centres of an equirectangular (h, w) grid -> (3, h * w) float32."""
    el = (np.arange(h) + 0.5) / h * np.pi
    az = ((np.arange(w) + 0.5) / w - 0.5) * 2 * np.pi
    el, az = np.meshgrid(el, az, indexing="ij")
    return np.stack([np.sin(el) * np.cos(az), np.sin(el) * np.sin(az), np.cos(el)]).reshape(3, -1).astype(
        np.float32)


def random_environment(rng: np.random.Generator, noise: ValueNoise,
                       photos: Sequence[np.ndarray] = ()) -> Environment:
    """A random background: flat colour, gradient, fBm-noise panorama or a photo panorama."""
    kinds, weights = ["flat", "gradient", "noise"], [0.2, 0.35, 0.25]
    if photos:
        kinds.append("photo")
        weights.append(0.35)
    kind = rng.choice(kinds, p=np.asarray(weights) / sum(weights))
    rotation = Rotation.random(random_state=rng).as_matrix().astype(np.float32)
    if kind == "flat":
        return FlatEnvironment(random_color(rng, val=(0.1, 1.0)))
    if kind == "gradient":
        up = np.array([0, 0, 1], np.float32) if rng.random() < 0.7 else _random_direction(rng)
        colors = np.stack([random_color(rng, val=(0.1, 0.8)), random_color(rng), random_color(rng)])
        return GradientEnvironment(colors, up, rng.uniform(1.0, 6.0))
    if kind == "noise":
        dirs = _sphere_grid(32, 64)
        v = noise.fbm(dirs * rng.uniform(1.5, 4.0), int(rng.integers(2, 5))).reshape(32, 64)
        colors = np.stack([random_color(rng, val=(0.1, 1.0)) for _ in range(3)])
        pano = np.moveaxis(ramp(v.reshape(-1), colors).reshape(3, 32, 64), 0, -1)
        # upsample x8 with the azimuth wrapped around (no seam at +-180 deg)
        wrapped = np.concatenate([pano[:, -2:], pano, pano[:, :2]], axis=1)
        big = cv2.resize(wrapped, (8 * wrapped.shape[1], 256), interpolation=cv2.INTER_CUBIC)[:, 16:-16]
        return PanoramaEnvironment(np.ascontiguousarray(big), rotation, "noise")
    photo = photos[int(rng.integers(len(photos)))]
    return CubePhotoEnvironment(photo, rotation, rng.uniform(0.6, 1.0))


# photos (optional)


@functools.lru_cache(maxsize=16)
def list_photos(photo_dir: str) -> tuple[Path, ...]:
    """Image files under ``photo_dir`` (a folder, searched recursively, or a glob pattern), sorted."""
    if any(ch in photo_dir for ch in "*?["):
        roots = [Path(p) for p in sorted(glob.glob(photo_dir))]
    else:
        roots = [Path(photo_dir)]
    files: list[Path] = []
    for root in roots:
        if root.is_file():
            files.append(root)
        elif root.is_dir():
            files.extend(p for p in root.rglob("*") if p.suffix.lower() in PHOTO_SUFFIXES)
    return tuple(sorted(set(files)))


@functools.lru_cache(maxsize=64)
def load_photo(path: Path, max_side: int = 256) -> np.ndarray:
    """An RGB photo as float32 (h, w, 3) in [0, 1], longer side at most ``max_side`` (read-only, cached)."""
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise ValueError(f"cannot read photo {path}")
    scale = max_side / max(image.shape[:2])
    if scale < 1:
        image = cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    out = cv2.cvtColor(image, cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0
    out.setflags(write=False)
    return out


def sample_photos(rng: np.random.Generator, photo_dir, count: int = 2) -> list[np.ndarray]:
    """Up to ``count`` random photos from ``photo_dir`` (folder, glob, list of paths or None) -> list."""
    if photo_dir is None:
        return []
    if isinstance(photo_dir, (list, tuple)):
        files = tuple(sorted(Path(p) for p in photo_dir))
    else:
        files = list_photos(str(photo_dir))
    if not files:
        return []
    picks = rng.choice(len(files), size=min(count, len(files)), replace=False)
    return [load_photo(files[int(i)]) for i in sorted(picks)]
