"""Match guidance: an epipolar energy on Pluecker rays and Adam steps on the cameras that lower it.

Conventions: poses are world-to-camera OpenCV (``X_cam = R X + t``, +x right, +y down, +z forward),
``K`` in pixels of the full image, pixel coordinates with the top-left pixel's centre at (0.5, 0.5)
(as ``rayinit.epipolar`` and ``rayinit.geometry``). Matches are given per image pair (i, j) as pixel
arrays p (M, 2) in image i and q (M, 2) in image j.

A match gives one ray per image, <d, m> with unit d = normalize(R^T K^-1 [p, 1]) and m = c x d. Rays
of one 3-D point are coplanar: d_i . m_j + d_j . m_i = 0; the line-to-line distance
|d_i . m_j + d_j . m_i| / |d_i x d_j|, divided by the scene scale (mean distance of the camera
centres from their centroid, so the energy is invariant to a similarity of the world), goes through a
Cauchy loss. Each pair's matches are averaged (big pairs do not dominate) and pairs are averaged. A
cheirality term penalises closest points of the two lines that lie behind either camera.

Why the steps move cameras, not rays: moving R (so(3) increments, right-multiplied) and centres and
re-rendering the rays keeps every ray a pinhole ray with 6 parameters per image, while moving a
p x p ray grid directly only changes cells near matches and leaves a non-rigid bundle for the camera
fit (this variant was not measured). Measured here (exact depth correspondences of rendered scenes,
N = 5, 30 deg starts; see tests/test_guidance.py): fixing camera 0 as the gauge converges far slower
than leaving the gauge free (the energy is similarity invariant), 0.6 vs 0.95-1.0 rot@15; a constant
Adam rate stalls at a few degrees, so the rate decays geometrically; annealing the Cauchy scale from
1.0 to 0.003 of the scene plus 5 restarts chosen by energy took N = 3 from 0.56 to 1.0 rot@15 (a
start at 0.3 left one N = 8 camera in a local minimum).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

__all__ = ["Energy", "MatchSet", "RayGuide", "Refined", "confs", "epipolar_energy", "pack_matches",
           "refine_cameras"]

Matches = Mapping[tuple[int, int], tuple[np.ndarray | Tensor, np.ndarray | Tensor]]

confs: dict[str, dict] = {
    # a full refinement: annealed robust scale (coarse to fine), restarts chosen by energy
    "default": {"steps": 300, "lr": 0.05, "lr_end": 0.03, "robust_scale": (1.0, 0.003),
                "cheirality_weight": 1.0, "restarts": 2, "restart_deg": 30.0, "max_matches": 2048},
    # inside the sampler, after every x0 prediction: a few cheap steps
    "sampler": {"steps": 10, "lr": 0.01, "lr_end": 0.3, "robust_scale": (0.05, 0.02),
                "cheirality_weight": 1.0, "restarts": 0, "restart_deg": 0.0, "max_matches": 1024},
}


@dataclass(frozen=True)
class MatchSet:
    """All pairs' matches flattened: image indices ``i``, ``j`` (M,), pixels ``p``, ``q`` (M, 2),
    per-match weight ``weight`` (M,) (1 / matches of its pair), ``pair`` (M,) pair id, ``pairs``
    (n_pairs, 2) the two images of each pair."""

    i: Tensor
    j: Tensor
    p: Tensor
    q: Tensor
    weight: Tensor
    pair: Tensor
    pairs: Tensor

    @property
    def n_pairs(self) -> int:
        return len(self.pairs)


@dataclass(frozen=True)
class Energy:
    """Energy terms per sample: ``total`` (B,), ``per_image`` (B, N) (mean over the pairs of each image;
    0 for images without matches), ``epipolar`` (B,), ``cheirality`` (B,), ``distance`` (B, M)
    line-to-line distances over the scene scale."""

    total: Tensor
    per_image: Tensor
    epipolar: Tensor
    cheirality: Tensor
    distance: Tensor


@dataclass(frozen=True)
class Refined:
    """Refined world-to-camera OpenCV ``R`` (B, N, 3, 3), ``t`` (B, N, 3); ``energy`` (B,) and
    ``per_image`` (B, N) at the end (robust scale of the last step), ``initial`` (B,) before."""

    R: Tensor
    t: Tensor
    energy: Tensor
    per_image: Tensor
    initial: Tensor


def pack_matches(matches: Matches, n_images: int, max_per_pair: int | None = None,
                 generator: torch.Generator | None = None, dtype: torch.dtype = torch.float64) -> MatchSet:
    """Pixel matches per pair {(i, j): (p (M, 2), q (M, 2))} in rayinit pixels -> a MatchSet.

    Pairs with no match are skipped; ``max_per_pair`` keeps a random subset (from ``generator``)."""
    cols: dict[str, list[Tensor]] = {k: [] for k in ("i", "j", "p", "q", "weight", "pair", "pairs")}
    for (i, j), (p, q) in matches.items():
        if not (0 <= i < n_images and 0 <= j < n_images and i != j):
            raise ValueError(f"match pair {(i, j)} is not a pair of distinct images among {n_images}")
        p, q = torch.as_tensor(p, dtype=dtype).reshape(-1, 2), torch.as_tensor(q, dtype=dtype).reshape(-1, 2)
        if len(p) != len(q):
            raise ValueError(f"pair {(i, j)}: {len(p)} points in image {i} but {len(q)} in image {j}")
        if max_per_pair is not None and len(p) > max_per_pair:
            keep = torch.randperm(len(p), generator=generator)[:max_per_pair]
            p, q = p[keep], q[keep]
        if len(p) == 0:
            continue
        m = len(p)
        cols["i"].append(torch.full((m,), i))
        cols["j"].append(torch.full((m,), j))
        cols["p"].append(p)
        cols["q"].append(q)
        cols["weight"].append(torch.full((m,), 1.0 / m, dtype=dtype))
        cols["pair"].append(torch.full((m,), len(cols["pairs"])))
        cols["pairs"].append(torch.tensor([[i, j]]))
    if not cols["pairs"]:
        raise ValueError("no matches in any pair")
    return MatchSet(**{k: torch.cat(v) for k, v in cols.items()})


def _batched(R: Tensor, t: Tensor, K: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    if R.ndim == 3:
        R, t = R[None], t[None]
    return R, t, K.to(R).expand(R.shape[0], *K.shape[-3:])


def _camera_directions(K: Tensor, idx: Tensor, px: Tensor) -> Tensor:
    """K (B, N, 3, 3) in pixels: camera-frame directions K^-1 [px, 1] (B, M, 3) of pixels px (M, 2) of
    images idx (M,) (not normalised)."""
    u = torch.cat([px, torch.ones_like(px[:, :1])], dim=-1).to(K)
    return (torch.linalg.inv(K)[:, idx] @ u[None, :, :, None])[..., 0]


def _per_pair_mean(values: Tensor, matches: MatchSet) -> Tensor:
    """(B, M) per-match values -> (B, n_pairs) weighted means over each pair's matches."""
    out = values.new_zeros(values.shape[0], matches.n_pairs)
    return out.index_add(1, matches.pair, values * matches.weight.to(values))


def epipolar_energy(R: Tensor, t: Tensor, K: Tensor, matches: MatchSet, robust_scale: float = 0.01,
                    cheirality_weight: float = 1.0, min_sin: float = 1e-3) -> Energy:
    """World-to-camera OpenCV R (B, N, 3, 3) or (N, 3, 3), t (B, N, 3) or (N, 3), K (N, 3, 3) in pixels
    -> the epipolar energy of ``matches`` (rayinit pixels) per sample (see the module docstring).

    Per match: r = |d_i . m_j + d_j . m_i| / (max(|d_i x d_j|, min_sin) * scene scale), loss
    log(1 + (r / robust_scale)^2); cheirality: with s_i, s_j the signed distances along each ray from
    its camera centre to the lines' closest points (over the scene scale), h = relu(-s_i) + relu(-s_j)
    enters as h / (1 + h). Pair means, then the mean over pairs; total = epipolar + weight * cheirality.
    Invariant to any similarity of the world; differentiable in R and t.
    """
    R, t, K = _batched(R, t, K)
    c = -(R.transpose(-1, -2) @ t[..., None])[..., 0]  # (B, N, 3)
    v_i, v_j = _camera_directions(K, matches.i, matches.p), _camera_directions(K, matches.j, matches.q)
    return _energy(R, c, v_i, v_j, matches, robust_scale, cheirality_weight, min_sin)


def _energy(R: Tensor, c: Tensor, v_i: Tensor, v_j: Tensor, matches: MatchSet, robust_scale: float,
            cheirality_weight: float, min_sin: float = 1e-3) -> Energy:
    """``epipolar_energy`` from world-to-camera OpenCV R (B, N, 3, 3), centres c (B, N, 3) and the
    matches' camera-frame directions v_i, v_j (B, M, 3) (fixed while K is)."""
    scale = (c - c.mean(1, keepdim=True)).norm(dim=-1).mean(1).clamp_min(torch.finfo(R.dtype).tiny)
    Rt = R.transpose(-1, -2)
    d_i = torch.nn.functional.normalize((Rt[:, matches.i] @ v_i[..., None])[..., 0], dim=-1)
    d_j = torch.nn.functional.normalize((Rt[:, matches.j] @ v_j[..., None])[..., 0], dim=-1)
    c_i, c_j = c[:, matches.i], c[:, matches.j]
    m_i, m_j = torch.linalg.cross(c_i, d_i, dim=-1), torch.linalg.cross(c_j, d_j, dim=-1)
    sin = torch.linalg.cross(d_i, d_j, dim=-1).norm(dim=-1).clamp_min(min_sin)
    coplanar = (d_i * m_j).sum(-1) + (d_j * m_i).sum(-1)
    dist = coplanar.abs() / (sin * scale[:, None])
    rho = torch.log1p((dist / robust_scale) ** 2)
    w = c_i - c_j
    b, dw_i, dw_j = (d_i * d_j).sum(-1), (d_i * w).sum(-1), (d_j * w).sum(-1)
    s_i = (b * dw_j - dw_i) / (sin**2 * scale[:, None])
    s_j = (dw_j - b * dw_i) / (sin**2 * scale[:, None])
    h = torch.relu(-s_i) + torch.relu(-s_j)
    epi_pair, chi_pair = _per_pair_mean(rho, matches), _per_pair_mean(h / (1 + h), matches)
    pair_total = epi_pair + cheirality_weight * chi_pair
    n, ends = R.shape[1], matches.pairs.T.reshape(-1)  # image of each pair end, first ends then second
    count = torch.zeros(n, dtype=R.dtype).index_add(0, ends, torch.ones(len(ends), dtype=R.dtype))
    per_image = pair_total.new_zeros(R.shape[0], n).index_add(1, ends, pair_total.repeat(1, 2))
    per_image = per_image / count.clamp_min(1).to(per_image)
    return Energy(pair_total.mean(1), per_image, epi_pair.mean(1), chi_pair.mean(1), dist)


def _exp_so3(w: Tensor) -> Tensor:
    """Axis-angle vectors (..., 3) -> rotation matrices (..., 3, 3) (matrix exponential)."""
    z = torch.zeros_like(w[..., 0])
    x, y, v = w.unbind(-1)
    skew = torch.stack([torch.stack([z, -v, y], -1), torch.stack([v, z, -x], -1),
                        torch.stack([-y, x, z], -1)], -2)
    return torch.linalg.matrix_exp(skew)


def _random_rotations(shape: tuple[int, ...], deg: float, generator: torch.Generator | None,
                      dtype: torch.dtype) -> Tensor:
    """Rotations (*shape, 3, 3) by exactly ``deg`` degrees about uniformly random axes."""
    axis = torch.nn.functional.normalize(torch.randn(*shape, 3, generator=generator, dtype=dtype), dim=-1)
    return _exp_so3(axis * math.radians(deg))


def _share(conf: dict, matches: Matches) -> int:
    """Matches kept per pair: an equal share of ``conf["max_matches"]``, at least 16."""
    return max(16, conf["max_matches"] // max(1, len(matches)))


def _resolve(conf: str | Mapping) -> dict:
    if isinstance(conf, str):
        if conf not in confs:
            raise ValueError(f"unknown guidance conf {conf!r}; known: {sorted(confs)}")
        return dict(confs[conf])
    unknown = set(conf) - set(confs["default"])
    if unknown:
        known = sorted(confs["default"])
        raise ValueError(f"unknown guidance conf entries {sorted(unknown)}; known: {known}")
    return {**confs["default"], **conf}


def _descend(R0: Tensor, c0: Tensor, K: Tensor, matches: MatchSet, conf: dict, fixed: Tensor
             ) -> tuple[Tensor, Tensor]:
    """World-to-camera OpenCV R0 (B, N, 3, 3), centres c0 (B, N, 3) of a unit-scale world -> R, centres
    after ``conf["steps"]`` Adam steps with the robust scale annealed geometrically; cameras where
    ``fixed`` (N,) is True do not move."""
    dtype = R0.dtype
    R0, c0, K = R0.float(), c0.float(), K.float()  # float32 steps: twice as fast, final energy in float64
    B, N = R0.shape[:2]
    free = (~fixed).to(R0.dtype).reshape(1, N, 1)
    omega = torch.zeros(B, N, 3, dtype=R0.dtype, requires_grad=True)
    delta = torch.zeros(B, N, 3, dtype=R0.dtype, requires_grad=True)
    opt = torch.optim.Adam([omega, delta], lr=conf["lr"])
    hi, lo = conf["robust_scale"]
    steps = conf["steps"]
    v_i, v_j = _camera_directions(K, matches.i, matches.p), _camera_directions(K, matches.j, matches.q)
    for k in range(steps):
        frac = k / max(steps - 1, 1)
        scale = hi * (lo / hi) ** frac
        for group in opt.param_groups:
            group["lr"] = conf["lr"] * conf["lr_end"] ** frac
        R = R0 @ _exp_so3(omega * free)
        c = c0 + delta * free
        energy = _energy(R, c, v_i, v_j, matches, scale, conf["cheirality_weight"])
        opt.zero_grad()
        energy.total.sum().backward()
        opt.step()
    with torch.no_grad():
        R = R0 @ _exp_so3(omega * free)
        return _orthonormal(R.to(dtype)), (c0 + delta * free).to(dtype)


def _orthonormal(R: Tensor) -> Tensor:
    """The nearest rotations (SVD) of nearly orthonormal matrices (..., 3, 3)."""
    U, _, Vh = torch.linalg.svd(R)
    return U @ Vh


def refine_cameras(R: Tensor, t: Tensor, K: Tensor, matches: Matches | MatchSet,
                   conf: str | Mapping = "default", generator: torch.Generator | None = None,
                   fixed: np.ndarray | Tensor | None = None) -> Refined:
    """World-to-camera OpenCV R (B, N, 3, 3) or (N, 3, 3), t, K (N, 3, 3) in pixels, matches per pair in
    rayinit pixels -> cameras refined by Adam on ``epipolar_energy`` (intrinsics fixed).

    ``conf`` a name in ``confs`` or a dict overriding ``confs["default"]``: ``steps``, ``lr`` (radians
    and scene-scale units per step), ``robust_scale`` (start, end) annealed geometrically (coarse to
    fine), ``cheirality_weight``, ``restarts`` extra starts per sample with every free camera turned by
    ``restart_deg`` about a random axis (the lowest final energy wins), ``max_matches`` over all pairs
    (each pair keeps at most its share, and at least 16). ``fixed`` (N,) bool: cameras that do not move
    (e.g. SfM-posed ones; they also fix the gauge, else it stays free: the energy is similarity
    invariant, and a free gauge converged faster than camera 0 fixed). The input cameras are kept
    where no descent ends lower. Steps in float32 on the CPU, energies in float64; returns tensors
    of R's dtype and device, in R's world (same similarity as the input).
    """
    cfg = _resolve(conf)
    squeeze = R.ndim == 3
    R_in, t_in, K_in = _batched(R, t, K)
    R64, t64, K64 = (x.detach().double().cpu() for x in (R_in, t_in, K_in))
    if not isinstance(matches, MatchSet):
        matches = pack_matches(matches, R64.shape[1], _share(cfg, matches), generator)
    c = -(R64.transpose(-1, -2) @ t64[..., None])[..., 0]
    mean = c.mean(1, keepdim=True)
    scale = (c - mean).norm(dim=-1).mean(1).clamp_min(1e-12)[:, None, None]
    c_unit = (c - mean) / scale
    B, N = R64.shape[:2]
    fixed = torch.zeros(N, dtype=torch.bool) if fixed is None else torch.as_tensor(fixed, dtype=torch.bool)
    if fixed.shape != (N,):
        raise ValueError(f"fixed must hold one flag per camera ({N}), got shape {tuple(fixed.shape)}")
    starts = [R64]
    for _ in range(cfg["restarts"]):
        turn = _random_rotations((B, N), cfg["restart_deg"], generator, torch.float64)
        turn[:, fixed] = torch.eye(3, dtype=torch.float64)
        starts.append(turn @ R64)
    R_all = torch.cat(starts)
    K_all = K64.repeat(len(starts), 1, 1, 1)
    R_fit, c_fit = _descend(R_all, c_unit.repeat(len(starts), 1, 1), K_all, matches, cfg, fixed)
    c_fit = c_fit * scale.repeat(len(starts), 1, 1) + mean.repeat(len(starts), 1, 1)
    t_fit = -(R_fit @ c_fit[..., None])[..., 0]
    R_fit[:, fixed], t_fit[:, fixed] = R_all[:, fixed], t64.repeat(len(starts), 1, 1)[:, fixed]  # exact
    lo = cfg["robust_scale"][1]
    # the input is a candidate too: Adam's first steps move every parameter by about lr even at a minimum
    R_fit, t_fit, K_all = torch.cat([R_fit, R64]), torch.cat([t_fit, t64]), torch.cat([K_all, K64])
    with torch.no_grad():
        final = epipolar_energy(R_fit, t_fit, K_all, matches, lo, cfg["cheirality_weight"])
        initial = final.total[-B:]
    best = final.total.reshape(len(starts) + 1, B).argmin(0) * B + torch.arange(B)
    out = Refined(R_fit[best], t_fit[best], final.total[best], final.per_image[best], initial)
    out = Refined(*(x.to(R_in) for x in (out.R, out.t, out.energy, out.per_image, out.initial)))
    if squeeze:
        return Refined(out.R[0], out.t[0], out.energy[0], out.per_image[0], out.initial[0])
    return out


class RayGuide:
    """A sampler ``guide(x0, t) -> x0`` (``rayinit.models.diffusion``) for one scene: rays of each sample ->
    world-to-camera OpenCV cameras (``geometry.rays_to_cameras_centred``: principal point at the image
    centre), ``refine_cameras`` on the matches, the refined cameras re-rendered as rays of the same grid.

    ``crop_boxes`` (N, 4) and ``image_sizes`` (N, 2) (W, H) in original-image pixels, as from
    ``prepare_inputs``; matches in original-image pixels; ``to_internal`` / ``from_internal`` map the
    model's ray frame to the internal world frame and back (identity by default). After each call:
    ``energy`` (S,), ``per_image`` (S, N), ``cameras`` (R, t, K) per sample, ``calls``. A call whose rays
    admit no camera returns x0 unchanged (energy NaN).
    """

    def __init__(self, crop_boxes: Tensor, image_sizes: Tensor, grid: int, matches: Matches | MatchSet,
                 conf: str | Mapping = "sampler", to_internal=None, from_internal=None,
                 generator: torch.Generator | None = None) -> None:
        self.conf = _resolve(conf)
        self.boxes = torch.as_tensor(crop_boxes, dtype=torch.float64)
        self.sizes = torch.as_tensor(image_sizes, dtype=torch.float64)
        self.grid = grid
        n = len(self.boxes)
        self.matches = matches if isinstance(matches, MatchSet) else pack_matches(
            matches, n, _share(self.conf, matches), generator)
        self.to_internal = to_internal or (lambda x: x)
        self.from_internal = from_internal or (lambda x: x)
        self.generator = generator
        self.energy: Tensor | None = None
        self.per_image: Tensor | None = None
        self.cameras: tuple[Tensor, Tensor, Tensor] | None = None
        self.calls = 0

    def __call__(self, x0: Tensor, t: int) -> Tensor:
        from rayinit import geometry

        self.calls += 1
        S, N, P, _ = x0.shape
        rays = self.to_internal(x0).detach().double().cpu().reshape(S * N, P, 6)
        boxes, sizes = self.boxes.repeat(S, 1), self.sizes.repeat(S, 1)
        try:
            R, t_, K = geometry.rays_to_cameras_centred(rays, boxes, sizes, self.grid, iters=0)
        except ValueError:
            self.energy = torch.full((S,), float("nan"), dtype=torch.float64)
            return x0
        R, t_, K = R.reshape(S, N, 3, 3), t_.reshape(S, N, 3), K.reshape(S, N, 3, 3)
        with torch.enable_grad():
            out = refine_cameras(R, t_, K, self.matches, self.conf, self.generator)
        self.energy, self.per_image, self.cameras = out.energy, out.per_image, (out.R, out.t, K)
        guided = geometry.cameras_to_rays(out.R.reshape(-1, 3, 3), out.t.reshape(-1, 3), K.reshape(-1, 3, 3),
                                          boxes, self.grid)
        return self.from_internal(guided.reshape(S, N, P, 6).to(x0))
