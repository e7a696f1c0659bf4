"""Accuracy of rays -> cameras (plain DLT, robust IRLS, centred principal point) against ray noise.

Scenes: N cameras on a sphere (radius 2-4) looking near the origin, focal 1-2x a 224 px square crop
(square pixels; ``--aspect-jitter a`` draws fy / fx in 1 +- a) of a 640 x 480 image, principal point at
the image centre, normalised as in the paper (camera 0 R = I, |t_0| = 1). Noise
N(0, sigma^2) is added to all six ray components (directions are renormalised by the solver);
optionally a fraction of rays is replaced by random lines (outliers). Errors, median over all
cameras: rotation (deg), centre distance / scene scale (centroid to farthest camera), |f - f_true| / f.

Usage: .venv/bin/python benchmarks/rays_noise_curve.py [--sigmas 0,0.01,...] [--plot curve.png]
"""

from __future__ import annotations

import argparse
import math

import torch

from rayinit.conventions import camera_centers
from rayinit.geometry import (
    cameras_to_rays,
    normalize_scene,
    rays_to_cameras,
    rays_to_cameras_centred,
    rays_to_cameras_fixed_K,
    rays_to_cameras_robust,
)

F64 = torch.float64


def make_scenes(scenes: int, n: int, gen: torch.Generator, aspect_jitter: float = 0.0):
    """Stacked scenes: world-to-camera R, t (each scene normalised), K, boxes, scene ids."""
    Rs, ts = [], []
    for _ in range(scenes):
        c = torch.nn.functional.normalize(torch.randn(n, 3, generator=gen, dtype=F64), dim=-1)
        c = c * (2 + 2 * torch.rand(n, 1, generator=gen, dtype=F64))
        z = torch.nn.functional.normalize(0.3 * torch.randn(n, 3, generator=gen, dtype=F64) - c, dim=-1)
        up = torch.randn(n, 3, generator=gen, dtype=F64)
        x = torch.nn.functional.normalize(torch.linalg.cross(up, z), dim=-1)
        R = torch.stack([x, torch.linalg.cross(z, x), z], dim=1)
        R, t, _ = normalize_scene(R, -(R @ c[..., None])[..., 0])
        Rs.append(R)
        ts.append(t)
    m = scenes * n
    f = 224 * (1 + torch.rand(m, generator=gen, dtype=F64))
    K = torch.zeros(m, 3, 3, dtype=F64)
    K[:, 0, 0], K[:, 1, 1] = f, f * (1 + aspect_jitter * (2 * torch.rand(m, generator=gen, dtype=F64) - 1))
    K[:, 0, 2], K[:, 1, 2], K[:, 2, 2] = 320, 240, 1
    boxes = torch.tensor([[208.0, 128.0, 432.0, 352.0]], dtype=F64).expand(m, 4).contiguous()
    return torch.cat(Rs), torch.cat(ts), K, boxes, torch.arange(scenes).repeat_interleave(n)


def rotation_error_deg(A: torch.Tensor, B: torch.Tensor) -> torch.Tensor:
    M = A @ B.transpose(-2, -1) - torch.eye(3, dtype=A.dtype)
    return torch.rad2deg(2 * torch.asin((torch.linalg.matrix_norm(M) / math.sqrt(8)).clamp(max=1)))


def scene_scale(c: torch.Tensor, scene: torch.Tensor) -> torch.Tensor:
    """Per camera: distance from its scene's centroid to the scene's farthest camera."""
    out = torch.empty(c.shape[0], dtype=c.dtype)
    for s in scene.unique():
        sel = scene == s
        out[sel] = (c[sel] - c[sel].mean(0)).norm(dim=-1).max()
    return out


def corrupt(rays: torch.Tensor, sigma: float, outliers: float, gen: torch.Generator) -> torch.Tensor:
    noisy = rays + sigma * torch.randn(rays.shape, generator=gen, dtype=rays.dtype)
    if outliers > 0:
        mask = torch.rand(rays.shape[:2], generator=gen) < outliers
        d = torch.nn.functional.normalize(torch.randn(*rays.shape[:2], 3, generator=gen, dtype=F64), dim=-1)
        p = 2 * torch.randn(*rays.shape[:2], 3, generator=gen, dtype=F64)
        noisy = torch.where(mask[..., None], torch.cat([d, torch.linalg.cross(p, d)], -1), noisy)
    return noisy


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sigmas", default="0,0.01,0.02,0.05,0.1,0.2", help="comma-separated noise levels")
    parser.add_argument("--outliers", default="0,0.2", help="comma-separated outlier fractions")
    parser.add_argument("--scenes", type=int, default=16, help="scenes (default 16)")
    parser.add_argument("--cameras", type=int, default=8, help="cameras per scene (default 8)")
    parser.add_argument("--grid", type=int, default=16, help="rays per side (default 16)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--aspect-jitter", type=float, default=0.0, help="fy / fx drawn in 1 +- this")
    parser.add_argument("--plot", default=None, help="write a PNG plot to this path (needs matplotlib)")
    args = parser.parse_args()
    sigmas = [float(s) for s in args.sigmas.split(",")]
    fractions = [float(s) for s in args.outliers.split(",")]

    gen = torch.Generator().manual_seed(args.seed)
    R, t, K, boxes, scene = make_scenes(args.scenes, args.cameras, gen, args.aspect_jitter)
    sizes = torch.tensor([[640, 480]]).expand(K.shape[0], 2)
    rays = cameras_to_rays(R, t, K, boxes, args.grid)
    c = camera_centers(R, t)
    scale = scene_scale(c, scene)
    solvers = {"plain": rays_to_cameras, "robust": rays_to_cameras_robust,
               "centred": lambda r, b, g: rays_to_cameras_centred(r, b, sizes, g)}
    print(f"{args.scenes} scenes x {args.cameras} cameras x {args.grid**2} rays, float64, medians;")
    print("fixed_K: rotation with the true K given (rays_to_cameras_fixed_K), for reference")
    results: dict[tuple[float, str], list[tuple[float, float, float]]] = {}
    for frac in fractions:
        print(f"\noutlier fraction {frac:g}")
        pr = f"{'plain':>9} {'robust':>9} {'centred':>9}"
        print(f"{'sigma':>6} | {'rot deg':^39} | {'centre / scale':^29} | {'focal rel':^29}")
        print(f"{'':>6} | {pr} {'fixed_K':>9} | {pr} | {pr}")
        for sigma in sigmas:
            noisy = corrupt(rays, sigma, frac, gen)
            row = {}
            for name, solve in solvers.items():
                R2, t2, K2 = solve(noisy, boxes, args.grid)
                f_err = ((K2[:, 0, 0] - K[:, 0, 0]).abs() + (K2[:, 1, 1] - K[:, 1, 1]).abs()) / (
                    K[:, 0, 0] + K[:, 1, 1]
                )
                row[name] = (
                    rotation_error_deg(R2, R).median().item(),
                    ((camera_centers(R2, t2) - c).norm(dim=-1) / scale).median().item(),
                    f_err.median().item(),
                )
                results.setdefault((frac, name), []).append(row[name])
            Rf, _ = rays_to_cameras_fixed_K(noisy, K, boxes, args.grid)
            rot_fixed = rotation_error_deg(Rf, R).median().item()
            results.setdefault((frac, "fixed_K"), []).append((rot_fixed, math.nan, math.nan))
            p, r, q = row["plain"], row["robust"], row["centred"]
            groups = ([p[0], r[0], q[0], rot_fixed], [p[1], r[1], q[1]], [p[2], r[2], q[2]])
            print(f"{sigma:6.3f} | " + " | ".join(" ".join(f"{v:9.4f}" for v in grp) for grp in groups))

    if args.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
        titles = ["rotation error (deg)", "centre error / scene scale", "focal error (relative)"]
        styles = (("plain", "C0", "o"), ("robust", "C1", "s"), ("centred", "C3", "D"), ("fixed_K", "C2", "^"))
        for k, ax in enumerate(axes):
            for i, frac in enumerate(fractions):
                for name, color, marker in styles:
                    if name == "fixed_K" and k > 0:
                        continue
                    ys = [v[k] for v in results[(frac, name)]]
                    ls = ["-", "--", ":", "-."][i % 4]
                    ax.plot(sigmas, ys, color=color, marker=marker, ls=ls, label=f"{name}, outliers {frac:g}")
            ax.set_xlabel("ray noise sigma")
            ax.set_title(titles[k])
            ax.set_yscale("symlog", linthresh=1e-3)
            ax.grid(alpha=0.3)
        axes[0].legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(args.plot, dpi=120)
        print(f"\nplot written to {args.plot}")


if __name__ == "__main__":
    main()
