"""Match guidance: the epipolar energy on rays, its gradient steps, and the sampler hook."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from rayinit import metrics
from rayinit.data.correspondences import exact_matches
from rayinit.data.synthetic import look_at, synthesize
from rayinit.guidance import epipolar_energy, pack_matches, refine_cameras
from rayinit.models import load_model, predict_cameras
from rayinit.models.diffusion import NoiseScheduler, ddim_sample, ddim_timesteps, ddpm_sample, project_rays

torch.set_num_threads(1)


def random_rig(n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, np.ndarray]:
    """World-to-camera OpenCV look-at cameras around the origin (K in pixels of 320 x 240) and 200
    random points near the origin."""
    rng = np.random.default_rng(seed)
    dirs = rng.normal(size=(n, 3))
    dirs[:, 2] = np.abs(dirs[:, 2]) + 0.3
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    R = np.stack([look_at(-d, rng.normal(0, 0.1)) for d in dirs])
    c = dirs * rng.uniform(3, 5, (n, 1)) + rng.normal(0, 0.05, (n, 3))
    t = -np.einsum("nij,nj->ni", R, c)
    f = rng.uniform(250, 400, n)
    K = np.zeros((n, 3, 3))
    K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2], K[:, 2, 2] = f, f, 160, 120, 1
    points = rng.uniform(-0.8, 0.8, (200, 3))
    return torch.tensor(R), torch.tensor(t), torch.tensor(K), points


def project(R, t, K, points: np.ndarray) -> np.ndarray:
    """World-to-camera OpenCV cameras, K in pixels, points (M, 3) -> pixels (N, M, 2)."""
    x = np.einsum("nij,mj->nmi", np.asarray(R), points) + np.asarray(t)[:, None]
    uvw = np.einsum("nij,nmj->nmi", np.asarray(K), x)
    return uvw[..., :2] / uvw[..., 2:]


def all_pairs(px: np.ndarray) -> dict:
    n = len(px)
    return {(i, j): (px[i], px[j]) for i in range(n) for j in range(i + 1, n)}


def perturb(R: torch.Tensor, t: torch.Tensor, deg: float, centre_noise: float, seed: int
            ) -> tuple[torch.Tensor, torch.Tensor]:
    """World-to-camera OpenCV cameras with every rotation turned by ``deg`` about a random axis and
    centres moved by Gaussian noise of ``centre_noise`` times the scene scale."""
    rng = np.random.default_rng(seed)
    n = len(R)
    axes = rng.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    turn = Rotation.from_rotvec(axes * np.radians(deg)).as_matrix()
    c = -np.einsum("nji,nj->ni", R.numpy(), t.numpy())
    scale = np.linalg.norm(c - c.mean(0), axis=1).mean()
    c = c + rng.normal(0, centre_noise * scale, c.shape)
    R_new = turn @ R.numpy()
    return torch.tensor(R_new), torch.tensor(-np.einsum("nij,nj->ni", R_new, c))


def test_energy_zero_for_true_cameras_and_similarity_invariant():
    R, t, K, points = random_rig(5, 0)
    matches = pack_matches(all_pairs(project(R, t, K, points)), 5)
    e = epipolar_energy(R, t, K, matches, robust_scale=0.01)
    assert float(e.total) < 1e-12 and float(e.distance.max()) < 1e-8
    R_p, t_p = perturb(R, t, 5.0, 0.02, 1)
    e_p = epipolar_energy(R_p, t_p, K, matches, robust_scale=0.01)
    Q = torch.tensor(Rotation.from_rotvec([0.3, -1.2, 0.7]).as_matrix())
    s, shift = 3.7, torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64)
    for Ra, ta, ea in ((R, t, e), (R_p, t_p, e_p)):
        c = -(Ra.transpose(1, 2) @ ta[..., None])[..., 0]
        R_s = Ra @ Q.T
        t_s = -(R_s @ (s * c @ Q.T + shift)[..., None])[..., 0]
        eb = epipolar_energy(R_s, t_s, K, matches, robust_scale=0.01)
        torch.testing.assert_close(eb.total, ea.total, atol=1e-10, rtol=1e-9)
        torch.testing.assert_close(eb.per_image, ea.per_image, atol=1e-10, rtol=1e-9)
    assert float(e_p.total) > 1.0


def test_energy_large_for_a_wrong_relative_rotation():
    R, t, K, points = random_rig(4, 2)
    matches = pack_matches(all_pairs(project(R, t, K, points)), 4)
    R_w = R.clone()
    R_w[2] = torch.tensor(Rotation.from_rotvec([0.0, 0.5, 0.0]).as_matrix()) @ R[2]
    e = epipolar_energy(R_w, t, K, matches, robust_scale=0.01)
    assert float(e.total) > 1.0  # half of the pairs hold camera 2, each ~2.6 (Cauchy at 0.01 of the scene)
    assert int(e.per_image.argmax()) == 2 and float(e.per_image[0, 2]) > 2.0


def test_cheirality_catches_the_twisted_pair():
    """Turning camera 1 by 180 deg about the baseline keeps every pair of rays coplanar (epipolar
    distance ~0) but puts the points behind it: only the cheirality term sees it."""
    R, t, K, points = random_rig(2, 3)
    matches = pack_matches(all_pairs(project(R, t, K, points)), 2)
    c = -(R.transpose(1, 2) @ t[..., None])[..., 0]
    axis = (c[1] - c[0]) / (c[1] - c[0]).norm()
    R_b = torch.tensor(Rotation.from_rotvec(axis.numpy() * np.pi).as_matrix())
    R_f = R.clone()
    R_f[1] = R[1] @ R_b.T
    t_f = -(R_f @ c[..., None])[..., 0]
    true, flipped = (epipolar_energy(Ra, ta, K, matches, 0.01) for Ra, ta in ((R, t), (R_f, t_f)))
    assert float(flipped.distance.max()) < 1e-8 and float(true.cheirality) == 0.0
    assert float(flipped.cheirality) > 0.3 and float(flipped.total) > 0.3


@pytest.mark.parametrize("n", [3, 5, 8])  # about 3 s each
def test_guidance_recovers_30_degree_starts_on_a_rendered_scene(n):
    """Exact correspondences from the rendered depth; every camera turned by 30 deg and its centre moved:
    guidance alone brings rot@15 from at most 50 % to at least 90 %."""
    starts, accs = [], []
    for seed in range(2):
        views = synthesize(seed, n, size=128, max_arc_deg=90.0)  # views that share surface
        cams = views.cameras
        R, t, K = (torch.tensor(x) for x in (cams.R, cams.t, cams.K))
        matches = exact_matches(views, seed)
        R0, t0 = perturb(R, t, 30.0, 0.05, 10 + seed)
        out = refine_cameras(R0, t0, K, matches, generator=torch.Generator().manual_seed(seed))
        starts.append(metrics.rotation_accuracy(R0.numpy(), cams.R))
        accs.append(metrics.rotation_accuracy(out.R.numpy(), cams.R))
    assert np.mean(starts) <= 0.5 and np.mean(accs) >= 0.9, (starts, accs)


@pytest.mark.parametrize("sampler", ["ddpm", "ddim"])
def test_sampler_continues_from_the_guided_x0(sampler):
    schedule = NoiseScheduler()
    gen = torch.Generator().manual_seed(0)
    x_T = torch.randn(2, 3, 4, 6, generator=gen)
    weights = torch.randn(6, 6, generator=gen) * 0.3

    def denoise(x, t):
        return x @ weights + 0.01 * t

    calls = []

    def guide(x0, t):
        calls.append(t)
        return project_rays(x0 + torch.tensor([0.5, 0, 0, 0, 0.2, 0]))

    def run(den, g=None):
        if sampler == "ddpm":
            return ddpm_sample(den, x_T, schedule, stop_t=90, guide=g)
        return ddim_sample(den, x_T, schedule, steps=4, stop_t=29, guide=g)

    guided = run(denoise, guide)
    expected_ts = list(range(99, 89, -1)) if sampler == "ddpm" else ddim_timesteps(schedule, 4, 29)
    assert calls == expected_ts
    # the same as a denoiser whose prediction is the guided x0: sampling continued from guide's output
    folded = run(lambda x, t: guide(project_rays(denoise(x, t)), t))
    torch.testing.assert_close(guided, folded)
    assert not torch.allclose(guided, run(denoise))


def rig_matches(seed: int) -> tuple[dict, np.ndarray]:
    """Exact matches in original pixels of random look-at cameras whose principal points are the
    image centres (320 x 240), and the cameras' rotations."""
    R, t, K, points = random_rig(3, seed)
    return all_pairs(project(R, t, K, points)), R.numpy()


def test_predict_cameras_with_guidance_any_method(tiny_model):
    images = [np.full((240, 320, 3), 40 * k, np.uint8) for k in range(3)]
    matches, R_true = rig_matches(4)
    net = load_model(tiny_model)
    calls = []
    real = net.sample

    def spy(*args, guide=None, **kwargs):
        def counting(x0, t):
            calls.append(t)
            return guide(x0, t)
        return real(*args, guide=None if guide is None else counting, **kwargs)

    net.sample = spy
    for method, steps in (("diffusion", 3), ("regression", None)):
        calls.clear()
        plain = predict_cameras(images, model=net, method=method, steps=steps, samples=2)
        assert "energy" not in plain[0]
        preds = predict_cameras(images, model=net, method=method, steps=steps, samples=2, matches=matches,
                                guidance={"restarts": 1, "steps": 200})
        assert len(calls) == (3 if method == "diffusion" else 1)
        assert len(preds) == 2 and preds[0]["energy"] <= preds[1]["energy"]
        assert preds[0]["score"] == preds[0]["energy"] and preds[0]["energy_per_image"].shape == (3,)
        assert preds[0]["rays"].shape == plain[0]["rays"].shape
        acc_guided, acc_plain = (metrics.rotation_accuracy(p[0]["R"], R_true) for p in (preds, plain))
        assert acc_guided >= acc_plain
    # the final pass only: "start" is the unguided prediction exactly, rays too (run.py refits from them)
    final_only = predict_cameras(images, model=net, steps=3, matches=matches, sampler_guidance=None)
    plain = predict_cameras(images, model=net, steps=3)
    for key in ("R", "t", "rays"):
        np.testing.assert_array_equal(final_only[0]["start"][key], plain[0][key])


def test_fixed_cameras_stay_and_anchor_the_others():
    """With cameras 0..3 fixed at the truth, a camera turned by 40 deg and moved comes back to within
    2 deg in the fixed cameras' world; the fixed ones do not move (to the last digit)."""
    views = synthesize(3, 5, size=128, max_arc_deg=90.0)
    cams = views.cameras
    R, t, K = (torch.tensor(x) for x in (cams.R, cams.t, cams.K))
    R0, t0 = R.clone(), t.clone()
    R0[4] = torch.tensor(Rotation.from_rotvec([0.0, np.radians(40.0), 0.0]).as_matrix()) @ R[4]
    t0[4] = t[4] * 1.1
    fixed = np.array([True, True, True, True, False])
    out = refine_cameras(R0, t0, K, exact_matches(views, 3), generator=torch.Generator().manual_seed(0),
                         fixed=fixed)
    torch.testing.assert_close(out.R[:4], R[:4], atol=1e-9, rtol=0)
    torch.testing.assert_close(out.t[:4], t[:4], atol=1e-9, rtol=0)
    assert metrics.rotation_angle_deg(out.R[4].numpy() @ R[4].numpy().T) < 2.0
    with pytest.raises(ValueError, match="one flag per camera"):
        refine_cameras(R0, t0, K, exact_matches(views, 3), fixed=np.ones(3, bool))
